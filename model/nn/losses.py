"""The training objective: Algorithm 1's denoising loss, its x0 variant and geometric terms.

``diffusion_loss`` is the paper's loss when ``prediction = "eps"``, ``noise_levels = 1`` and no
geometric weight is set: one step s ~ U{1..S} and one noise draw per window, the motion context
replaced by its diffused version at the same s with probability p_d, and ||eps - eps_theta||^2.

Two additions, each off by default (``LossConfig``):

- ``noise_levels = K``: the encoder's input (x_d, c) does not depend on the diffusion step except
  for windows hit by data dropout, so one encoder pass serves K draws (s, eps) of the same window;
  the decoder runs K times. Windows hit by dropout keep one s for all K draws (x_d is diffused at
  that s, as Algorithm 1 requires), with K independent noise draws.
- ``prediction = "x0"`` (``DiffusionConfig.prediction``): the network regresses the clean future
  y0 instead of the noise (as CAMDM and MDM do), which allows geometric losses on its output in
  centimetres: bone lengths (against the recorded window's bones), joint velocities (frame to
  frame, including the step from the last history frame) and the feet's world displacement while
  the recorded foot is planted (poses are root-relative; the controls place them in the world).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from model.nn.config import PREDICTIONS, LossConfig
from model.nn.dropout import diffusion_dropout

CONTACT_SPEED_CM = 1.5  # cm per frame (30 cm/s at 20 fps): a recorded foot slower than this is planted


class Geometry(torch.nn.Module):
    """Normalized poses -> joint positions in cm, and the skeleton's bones and feet."""

    def __init__(self, pose_mean: np.ndarray, pose_std: np.ndarray, bones, feet, unit_cm: float,
                 control_mean: np.ndarray = (0.0, 0.0, 0.0), control_std: np.ndarray = (1.0, 1.0, 1.0)):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.asarray(pose_mean), dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(np.asarray(pose_std), dtype=torch.float32))
        self.register_buffer("c_mean", torch.as_tensor(np.asarray(control_mean), dtype=torch.float32))
        self.register_buffer("c_std", torch.as_tensor(np.asarray(control_std), dtype=torch.float32))
        b = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
        self.register_buffer("bone_a", torch.from_numpy(b[:, 0]))
        self.register_buffer("bone_b", torch.from_numpy(b[:, 1]))
        self.register_buffer("feet", torch.as_tensor(sorted(set(int(j) for j in feet)), dtype=torch.int64))
        self.unit_cm = float(unit_cm)

    @classmethod
    def from_data(cls, normalization, skeleton) -> "Geometry":
        feet = tuple(skeleton.heels) + tuple(skeleton.toes)
        return cls(normalization.pose_mean, normalization.pose_std, skeleton.bones(), feet, skeleton.unit_cm,
                   normalization.control_mean, normalization.control_std)

    def cm(self, x_n: torch.Tensor) -> torch.Tensor:
        """(..., P) normalized -> (..., J, 3) centimetres."""
        x = (x_n * self.std + self.mean) * self.unit_cm
        return x.reshape(*x.shape[:-1], -1, 3)

    def world_steps(self, joints: torch.Tensor, prev: torch.Tensor, controls_n: torch.Tensor) -> torch.Tensor:
        """Horizontal world displacement (cm) of every joint into each frame, in the previous frame's heading.

        Control t moves the root from frame t to t + 1: (X, Z) += R(h_t)(dx, dz), h += dr
        (``model.runtime.trajectory``), so with local positions p,
        R(h_t)^-1 (W_{t+1} - W_t) = R(dr_t) p_{t+1} + (dx_t, dz_t) - p_t.

        Args:
            joints: (N, T, J, 3) cm, frames 1..T; prev: (N, 1, J, 3) cm, frame 0.
            controls_n: (N, T, 3) normalized controls of frames 0..T-1.
        Returns:
            (N, T, J, 2) (lateral, forward) cm.
        """
        c = controls_n * self.c_std + self.c_mean  # (N, T, 3): metres, metres, radians
        dx, dz, dr = (c[..., k, None] for k in range(3))  # (N, T, 1)
        cos, sin = torch.cos(dr), torch.sin(dr)
        a, b = joints[..., 0], joints[..., 2]  # (N, T, J)
        rx, rz = a * cos + b * sin, -a * sin + b * cos  # R(dr) p_{t+1}
        before = torch.cat([prev, joints[:, :-1]], dim=1)
        return torch.stack([rx + dx * self.unit_cm - before[..., 0], rz + dz * self.unit_cm - before[..., 2]], dim=-1)

    def bone_lengths(self, joints: torch.Tensor) -> torch.Tensor:
        """(..., J, 3) -> (..., bones)."""
        return (joints[..., self.bone_a, :] - joints[..., self.bone_b, :]).norm(dim=-1)


def step_controls(control: torch.Tensor, horizon: int) -> torch.Tensor:
    """The controls that move the root into each future frame of a window: (B, T_h + T_p, 3) ->
    (B, T_p, 3), the last history frame's control, then the futures' but the last."""
    Th = control.shape[1] - horizon
    return control[:, Th - 1:Th - 1 + horizon]


def geometric_terms(geo: Geometry, x0_hat: torch.Tensor, y0: torch.Tensor, last_hist: torch.Tensor,
                    controls: torch.Tensor) -> dict[str, torch.Tensor]:
    """Bone, velocity and planted-foot errors of predicted clean futures.

    Args:
        x0_hat, y0: (N, T_p, P) normalized prediction and recording.
        last_hist: (N, P) normalized last history frame (the clean one).
        controls: (N, T_p, 3) normalized controls of the frames before each future frame
            (``step_controls``): they place the feet in the world.
    Returns:
        {"bone": cm^2, "velocity": (cm/frame)^2, "foot": (cm/frame)^2}, scalar tensors. ``foot``
        is the predicted horizontal world displacement of the feet in the frames where the
        recorded foot is planted (world speed below CONTACT_SPEED_CM per frame): skating.
    """
    jp, jt = geo.cm(x0_hat), geo.cm(y0)  # (N, T_p, J, 3)
    h = geo.cm(last_hist)[:, None]  # (N, 1, J, 3)
    bone = (geo.bone_lengths(jp) - geo.bone_lengths(jt)).square().mean()
    vp = torch.diff(torch.cat([h, jp], dim=1), dim=1)  # (N, T_p, J, 3)
    vt = torch.diff(torch.cat([h, jt], dim=1), dim=1)
    velocity = (vp - vt).square().sum(-1).mean()
    wp = geo.world_steps(jp[:, :, geo.feet], h[:, :, geo.feet], controls)  # (N, T_p, F, 2)
    wt = geo.world_steps(jt[:, :, geo.feet], h[:, :, geo.feet], controls)
    planted = (wt.norm(dim=-1) < CONTACT_SPEED_CM).to(wp.dtype)  # (N, T_p, F)
    foot = (wp.square().sum(-1) * planted).sum() / planted.sum().clamp(min=1.0)
    return {"bone": bone, "velocity": velocity, "foot": foot}


def diffusion_loss(
    model: torch.nn.Module,
    motion: torch.Tensor,
    control: torch.Tensor,
    y0: torch.Tensor,
    alpha_bars: torch.Tensor,
    rate: float,
    generator: torch.Generator | None,
    s: torch.Tensor | None = None,
    noise: torch.Tensor | None = None,
    *,
    prediction: str = "eps",
    loss: LossConfig = LossConfig(),
    geometry: Geometry | None = None,
    style: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of one batch and its parts.

    Args:
        model: ``MoDiff`` (or DDP around it): ``encode(motion, control)`` and ``denoise(y_s, s, ctx)``.
        motion (B, T_h, P), control (B, T_h+T_p, 3), y0 (B, T_p, P): a normalized batch.
        alpha_bars: (S,) float32 a_bar_1..a_bar_S.
        rate: diffusion data dropout rate p_d.
        generator: draws s, eps and the dropout (unless s and noise are given).
        s: optional steps (B,) or (B, K); noise: optional (B, T_p, P) or (B, K, T_p, P).
        prediction: "eps" (the paper) or "x0".
        loss: K and the geometric weights (geometric terms need ``prediction = "x0"``).
        geometry: required when a geometric weight is set.
        style: a styled model's per-frame style weights (B, T_h+T_p, K), beside ``control``.
    Returns:
        (scalar loss, {"mse": ..., "bone": ..., ...} as floats).
    """
    if prediction not in PREDICTIONS:
        raise ValueError(f"prediction: expected one of {list(PREDICTIONS)}, got {prediction!r}")
    if loss.geometric and (prediction != "x0" or geometry is None):
        raise ValueError("geometric loss terms need prediction = 'x0' and a Geometry")
    B, Tp, P = y0.shape
    S = alpha_bars.shape[0]
    K = loss.noise_levels
    if s is None:
        s = torch.randint(1, S + 1, (B, K), generator=generator, device=y0.device)
    s = s.reshape(B, -1)
    if noise is None:
        noise = torch.randn((B, K, Tp, P), generator=generator, device=y0.device)
    noise = noise.reshape(B, -1, Tp, P)
    K = s.shape[1]
    x_d, dropped = diffusion_dropout(motion, s[:, 0], rate, alpha_bars, generator=generator)
    if K > 1 and bool(dropped.any()):  # x_d was diffused at s[:, 0]: every draw of that window uses it
        s = torch.where(dropped[:, None], s[:, :1].expand(B, K), s)
    ab = alpha_bars[s.reshape(-1) - 1].view(B * K, 1, 1)
    y0k = y0[:, None].expand(B, K, Tp, P).reshape(B * K, Tp, P)
    eps = noise.reshape(B * K, Tp, P)
    y_s = ab.sqrt() * y0k + (1.0 - ab).sqrt() * eps  # eq. 2
    styled = {} if style is None else {"style": style}  # (B, T_h+T_p, K): a styled model only
    out = model(x_d, control, y_s, s.reshape(-1), repeat=K, **styled).float()  # forward, not encode/denoise: DDP hooks run
    target = eps if prediction == "eps" else y0k
    mse = F.mse_loss(out, target)
    total = mse
    parts = {"mse": float(mse.detach())}
    if loss.geometric:
        last = motion[:, -1][:, None].expand(B, K, P).reshape(B * K, P)
        steps = step_controls(control, Tp)[:, None].expand(B, K, Tp, control.shape[-1]).reshape(B * K, Tp, -1)
        g = geometric_terms(geometry, out, y0k, last, steps)
        for name in ("bone", "velocity", "foot"):
            w = getattr(loss, name)
            if w > 0:
                total = total + w * g[name]
            parts[name] = float(g[name].detach())
    return total, parts
