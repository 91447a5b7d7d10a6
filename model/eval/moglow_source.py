"""A MoGlow training run as an evaluation source (``modiff eval --moglow [LABEL=]RUN_DIR``).

MoGlow is not served, so its rollout runs in PyTorch (``model.nn.moglow.sample``, imported only
here): one frame per step, the coupling LSTMs' states carried along, temperature ``eps_std``.
It gets the protocol's clips, histories, controls, frame counts and per-row seeds like every
other source. It has no reconstruction: in Table II it generates from the zeroed context and its
RMSE_re columns stay empty. Its output does not depend on the diffusion sampler setting, so the
frames of one call are reused for every setting.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from model.eval.sources import Setting, Source
from model.skeleton import Skeleton


class MoGlowSource(Source):
    kind = "moglow"
    can_reconstruct = False

    def __init__(self, path: str | Path, label: str | None = None, threads: int = 1, eps_std: float | None = None) -> None:
        import torch

        from model.runtime.normalization import Normalization
        from model.nn.moglow_train import load_moglow_run

        torch.set_num_threads(max(1, int(threads)))
        self.path = Path(path)
        self.model, self.cfg, ck = load_moglow_run(self.path)
        self.eps_std = float(self.cfg.eps_std if eps_std is None else eps_std)
        if not self.eps_std > 0:
            raise ValueError(f"--eps-std: expected > 0, got {self.eps_std}")
        self.norm = Normalization.from_dict(ck["normalization"])
        self.skeleton, self.fps = Skeleton.from_dict(ck["skeleton"]), float(ck["fps"])
        self.history_frames, self.horizon_frames = self.cfg.flow.history_frames, 1
        self.schedule_steps, self.default_frames_per_step = 0, 1
        self.pose_mean = np.asarray(self.norm.pose_mean, np.float64)
        data = ck.get("data", {}) or {}
        self.data_file = data.get("file") or None
        test = (data.get("indices") or {}).get("test")
        self.test_indices = [int(i) for i in test] if test else None
        val = (ck.get("history") or {}).get("val") or []
        f, t = self.cfg.flow, self.cfg.train
        self.info = {
            "model": {"name": "moglow", "preset": self.cfg.preset, "flow_steps": f.flow_steps, "hidden": f.hidden,
                      "lstm_layers": f.lstm_layers, "pose_dropout": t.pose_dropout, "eps_std": self.eps_std},
            "training": {"steps": int(ck.get("step", 0)), "seconds": float(ck.get("seconds", 0.0)),
                         "parameters": int(ck.get("parameters", 0)), "data_file": self.data_file or "",
                         "validation_nll_per_dim": float(val[-1][1]) if val else None},
        }
        self.label = label or self.path.name or "MoGlow"
        self._cache: tuple[str, np.ndarray] | None = None

    def generate(self, history: np.ndarray, controls: np.ndarray, seeds: np.ndarray, setting: Setting) -> np.ndarray:
        """(B, T_h, P) history and (B, T_h + F, 3) controls in data units -> (B, F, P)."""
        # ``setting.stream`` is ignored: the rollout (``model.nn.moglow.sample``) generates frame j
        # from the poses before it and the controls up to control j only, never a later one, so a
        # stream that sends one control per frame gets exactly these frames.
        from model.nn.moglow import sample
        from model.runtime.rollout import make_rng

        key = _digest(history, controls, seeds)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1].copy()
        out = sample(self.model, self.norm.normalize_pose(history), self.norm.normalize_control(controls),
                     [make_rng(int(s)) for s in seeds], eps_std=self.eps_std)
        frames = self.norm.denormalize_pose(out)
        self._cache = (key, frames)
        return frames.copy()

    def reconstruct(self, poses, controls, seeds, setting):
        raise NotImplementedError("MoGlow has no reconstruction")

    def describe(self) -> dict:
        return {**super().describe(), "diffusion_steps": None}


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()
