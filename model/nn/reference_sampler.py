"""PyTorch reference sampler: paper Algorithm 2, autoregressive, DDPM or DDIM.

The network runs in torch; every update is the numpy sampler of ``model.runtime.samplers`` and
every random draw follows docs/CONTRACTS.md ("Randomness"): per request and per autoregressive
step, ``y_S = rng.standard_normal((T_p, P), float32)``, then for DDPM one
``z = rng.standard_normal((T_p, P), float32)`` before each update whose ``s_prev > 0``. With the
same generators the ONNX runtime must reproduce these frames up to float error.

All arrays are normalized (the runtime's GenerationJob works in normalized space too).
"""

from __future__ import annotations

import numpy as np
import torch

from model.runtime.samplers import SamplerSpec
from model.runtime.schedule import NoiseSchedule


def control_window(history_control: np.ndarray, controls: np.ndarray, done: int, horizon: int) -> np.ndarray:
    """Controls of one window: the T_h history controls, then controls[done + j] for j < T_p.

    Beyond the last given control, the last one repeats (CONTRACTS, "Windows").
    Args: history_control (T_h, 3), controls (N, 3). Returns (T_h + T_p, 3).
    """
    idx = np.minimum(done + np.arange(horizon), len(controls) - 1)
    return np.concatenate([history_control, controls[idx]], axis=0)


@torch.no_grad()
def denoise_window(
    model,
    schedule: NoiseSchedule,
    context: dict[str, torch.Tensor],
    sampler: SamplerSpec,
    rngs: list[np.random.Generator],
    shape: tuple[int, int],
    prediction: str = "eps",
) -> np.ndarray:
    """One reverse diffusion (Algorithm 2, or DDIM over the sampler's plan) for B windows.

    Args:
        model: anything with ``denoise(y_s, step, context)`` (e.g. ``MoDiff``) predicting ``prediction``.
        context: the encoder's outputs for the B windows.
        rngs: one generator per row; shape: (T_p, P).
    Returns:
        y_0, float32 (B, T_p, P).
    """
    impl = sampler.build(schedule, prediction)
    y = np.stack([r.standard_normal(shape, dtype=np.float32) for r in rngs])  # y_S, (B, T_p, P)
    B = len(rngs)
    for s, s_prev in zip(impl.timesteps(), impl.next_steps()):
        s_row, prev_row = np.full(B, s, np.int64), np.full(B, s_prev, np.int64)
        out = model.denoise(torch.from_numpy(y), torch.from_numpy(s_row), context).numpy()  # (B, T_p, P)
        z = np.stack([r.standard_normal(shape, dtype=np.float32) for r in rngs]) if impl.needs_noise(s_prev) else None
        y = impl.step(y, out, s_row, prev_row, z)
    return y


@torch.no_grad()
def sample(
    model,
    schedule: NoiseSchedule,
    history_motion: np.ndarray,
    history_control: np.ndarray,
    controls: np.ndarray,
    rngs: np.random.Generator | list[np.random.Generator],
    sampler: SamplerSpec | None = None,
    frames_per_step: int = 1,
    prediction: str = "eps",
    style: np.ndarray | None = None,
) -> np.ndarray:
    """Generate len(controls) frames autoregressively (paper Sec. III-C, Algorithm 2).

    Each autoregressive step encodes the window (last T_h poses, their controls and the next T_p
    controls), denoises T_p future poses, commits the first ``frames_per_step`` of them (fewer at
    the end) and slides the window.

    Args:
        model: ``MoDiff`` (or anything with ``encode``/``denoise`` and ``cfg.history_frames``/
            ``cfg.horizon_frames``), in eval mode.
        schedule: the noise schedule it was trained with.
        history_motion: (T_h, P) or (B, T_h, P) normalized past poses (only the last T_h are used).
        history_control: (T_h, 3) or (B, T_h, 3) normalized controls of those frames.
        controls: (N, 3) or (B, N, 3) normalized controls, one per frame to generate.
        rngs: one ``np.random.Generator`` per request (a single one for unbatched inputs).
        sampler: ``SamplerSpec`` (default: the paper's DDPM over all S steps).
        frames_per_step: frames committed per autoregressive step, 1..T_p.
        prediction: what the model's decoder predicts ("eps" or "x0", ``DiffusionConfig.prediction``).
        style: a styled model's per-frame style weights, (F, K) or (B, F, K), row i for frame
            i - T_h (the history's frames first); the window at generated frame j takes rows
            j .. j + T_h + T_p - 1, the last row repeating past the end. None: the default style
            (``model.runtime.style.default_style``) on every frame.
    Returns:
        float32 (N, P) or (B, N, P): the generated normalized poses.
    """
    single = np.ndim(history_motion) == 2
    hm = np.asarray(history_motion, np.float32)[None] if single else np.asarray(history_motion, np.float32)
    hc = np.asarray(history_control, np.float32)[None] if single else np.asarray(history_control, np.float32)
    ctrl = np.asarray(controls, np.float32)[None] if single else np.asarray(controls, np.float32)
    rngs = [rngs] if isinstance(rngs, np.random.Generator) else list(rngs)
    Th, Tp = model.cfg.history_frames, model.cfg.horizon_frames
    sampler = sampler or SamplerSpec("ddpm", schedule.steps)
    sampler.validate(schedule)
    if not 1 <= frames_per_step <= Tp:
        raise ValueError(f"frames_per_step: expected 1..{Tp}, got {frames_per_step}")
    B, N, P = hm.shape[0], ctrl.shape[1], hm.shape[2]
    if hm.shape[1] < Th or hc.shape[1] < Th:
        raise ValueError(f"history: expected at least {Th} frames, got {hm.shape[1]} poses and {hc.shape[1]} controls")
    if len(rngs) != B:
        raise ValueError(f"rngs: expected {B} generators, got {len(rngs)}")
    motion, hist_ctrl = hm[:, -Th:], hc[:, -Th:]  # (B, T_h, P), (B, T_h, 3)
    styles = _style_rows(model.cfg, style, B)  # (B, F, K) or None
    out = np.zeros((B, N, P), np.float32)
    done = 0
    while done < N:
        window = np.stack([control_window(hist_ctrl[b], ctrl[b], done, Tp) for b in range(B)])  # (B, T_h+T_p, 3)
        extra = ()
        if styles is not None:
            rows = np.minimum(done + np.arange(Th + Tp), styles.shape[1] - 1)
            extra = (torch.from_numpy(np.ascontiguousarray(styles[:, rows])),)  # (B, T_h+T_p, K)
        context = model.encode(torch.from_numpy(motion), torch.from_numpy(window), *extra)
        y0 = denoise_window(model, schedule, context, sampler, rngs, (Tp, P), prediction)  # (B, T_p, P)
        k = min(frames_per_step, N - done)
        out[:, done : done + k] = y0[:, :k]
        motion = np.concatenate([motion, y0[:, :k]], axis=1)[:, -Th:]
        hist_ctrl = np.concatenate([hist_ctrl, ctrl[:, done : done + k]], axis=1)[:, -Th:]
        done += k
    return out[0] if single else out


def _style_rows(cfg, style: np.ndarray | None, batch: int) -> np.ndarray | None:
    """Per-frame style weights (B, F, K) float32 for ``sample``, or None for an unstyled model."""
    names = tuple(getattr(cfg, "styles", ()))
    if not names:
        if style is not None:
            raise ValueError("style: this model has no styles")
        return None
    if style is None:
        from model.runtime.style import default_style

        style = np.zeros((1, len(names)), np.float32)
        style[0, names.index(default_style(names))] = 1.0
    style = np.asarray(style, np.float32)
    if style.ndim == 2:
        style = np.broadcast_to(style[None], (batch,) + style.shape)
    if style.shape[0] != batch or style.shape[-1] != len(names):
        raise ValueError(f"style: expected (F, {len(names)}) or ({batch}, F, {len(names)}), got {style.shape}")
    return style
