"""Per-dimension standardization whose statistics travel with the model (CONTRACTS "Normalization")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STD_FLOOR = 1e-3


@dataclass(frozen=True, eq=False)  # eq on arrays would be ambiguous
class Normalizer:
    """Standardize poses (..., P) and controls (..., 3): x_n = (x - mean) / std, std >= 1e-3.

    Fit it on the training split after augmentation (`Normalizer.fit(augment(train), P)`); the
    bundle manifest carries `to_dict()` and the runtime rebuilds it with `from_dict`.
    """

    pose_mean: np.ndarray  # (P,) float32
    pose_std: np.ndarray  # (P,) float32
    control_mean: np.ndarray  # (3,) float32
    control_std: np.ndarray  # (3,) float32

    def __post_init__(self) -> None:
        for name in ("pose_mean", "pose_std", "control_mean", "control_std"):
            value = np.asarray(getattr(self, name), dtype=np.float32).reshape(-1)
            if name.endswith("std"):
                value = np.maximum(value, np.float32(STD_FLOOR))
            object.__setattr__(self, name, value)
        if self.pose_mean.shape != self.pose_std.shape or self.control_mean.shape != self.control_std.shape:
            raise ValueError("Normalizer: mean and std shapes differ")

    @property
    def pose_dim(self) -> int:
        return int(self.pose_mean.shape[0])

    @classmethod
    def fit(cls, clips: np.ndarray, pose_dim: int) -> "Normalizer":
        """Statistics over every frame of clips (N, F, P + 3) (or frames (T, P + 3))."""
        flat = np.asarray(clips, dtype=np.float64).reshape(-1, np.shape(clips)[-1])  # (N*F, P+3)
        mean, std = flat.mean(axis=0), flat.std(axis=0)
        return cls(mean[:pose_dim], std[:pose_dim], mean[pose_dim:], std[pose_dim:])

    def normalize_pose(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x) - self.pose_mean) / self.pose_std).astype(np.float32)

    def denormalize_pose(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) * self.pose_std + self.pose_mean).astype(np.float32)

    def normalize_control(self, c: np.ndarray) -> np.ndarray:
        return ((np.asarray(c) - self.control_mean) / self.control_std).astype(np.float32)

    def denormalize_control(self, c: np.ndarray) -> np.ndarray:
        return (np.asarray(c) * self.control_std + self.control_mean).astype(np.float32)

    def normalize_clips(self, clips: np.ndarray) -> np.ndarray:
        """Clips (..., P + 3) with poses and controls normalized."""
        clips = np.asarray(clips)
        p = self.pose_dim
        return np.concatenate([self.normalize_pose(clips[..., :p]), self.normalize_control(clips[..., p:])], axis=-1)

    def denormalize_clips(self, clips: np.ndarray) -> np.ndarray:
        clips = np.asarray(clips)
        p = self.pose_dim
        return np.concatenate([self.denormalize_pose(clips[..., :p]), self.denormalize_control(clips[..., p:])], axis=-1)

    def to_dict(self) -> dict:
        """Lists of floats: {"pose_mean", "pose_std", "control_mean", "control_std"} (JSON-able)."""
        return {k: [float(v) for v in getattr(self, k)] for k in ("pose_mean", "pose_std", "control_mean", "control_std")}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(d["pose_mean"], d["pose_std"], d["control_mean"], d["control_std"])
