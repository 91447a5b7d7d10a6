"""Per-feature standardization whose statistics travel with the model (CONTRACTS "Normalization").

One class for training and serving: ``model.nn`` fits it on the augmented training clips
(``Normalization.fit``), the bundle manifest carries ``to_dict()``, and the runtime rebuilds it
with ``from_dict``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STD_FLOOR = 1e-3  # a constant feature is divided by this, not by 0
FIELDS = ("pose_mean", "pose_std", "control_mean", "control_std")


@dataclass(frozen=True, eq=False)  # eq on arrays would be ambiguous
class Normalization:
    """Mean and std (float32) of poses (P,) and controls (C,); z = (x - mean) / std, std >= 1e-3."""

    pose_mean: np.ndarray
    pose_std: np.ndarray
    control_mean: np.ndarray
    control_std: np.ndarray

    def __post_init__(self) -> None:
        for name in FIELDS:
            v = np.asarray(getattr(self, name), dtype=np.float32)
            if v.ndim != 1 or not np.all(np.isfinite(v)):
                raise ValueError(f"normalization.{name}: expected a finite 1-d list, got shape {v.shape}")
            if name.endswith("std"):
                if np.any(v <= 0):
                    raise ValueError(f"normalization.{name}: every std must be > 0")
                v = np.maximum(v, np.float32(STD_FLOOR))
            object.__setattr__(self, name, v)
        if self.pose_mean.shape != self.pose_std.shape:
            raise ValueError("normalization: pose_mean and pose_std differ in length")
        if self.control_mean.shape != self.control_std.shape:
            raise ValueError("normalization: control_mean and control_std differ in length")

    @property
    def pose_dim(self) -> int:
        return int(self.pose_mean.shape[0])

    @classmethod
    def fit(cls, clips: np.ndarray, pose_dim: int) -> "Normalization":
        """Statistics over every frame of clips (N, F, P + C) (or frames (T, P + C)), std floored."""
        flat = np.asarray(clips, dtype=np.float64).reshape(-1, np.shape(clips)[-1])  # (N*F, P+C)
        mean, std = flat.mean(axis=0), np.maximum(flat.std(axis=0), STD_FLOOR)
        return cls(mean[:pose_dim], std[:pose_dim], mean[pose_dim:], std[pose_dim:])

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        return cls(*(np.asarray(d[k], dtype=np.float32) for k in FIELDS))

    def to_dict(self) -> dict:
        """Lists of floats: {"pose_mean", "pose_std", "control_mean", "control_std"} (JSON-able)."""
        return {k: getattr(self, k).astype(float).tolist() for k in FIELDS}

    def normalize_pose(self, x: np.ndarray) -> np.ndarray:
        """(..., P) raw -> normalized float32 (NaN stays NaN)."""
        return ((np.asarray(x, np.float32) - self.pose_mean) / self.pose_std).astype(np.float32)

    def denormalize_pose(self, z: np.ndarray) -> np.ndarray:
        """(..., P) normalized -> raw float32."""
        return (np.asarray(z, np.float32) * self.pose_std + self.pose_mean).astype(np.float32)

    def normalize_control(self, a: np.ndarray) -> np.ndarray:
        """(..., C) raw -> normalized float32."""
        return ((np.asarray(a, np.float32) - self.control_mean) / self.control_std).astype(np.float32)

    def denormalize_control(self, z: np.ndarray) -> np.ndarray:
        """(..., C) normalized -> raw float32."""
        return (np.asarray(z, np.float32) * self.control_std + self.control_mean).astype(np.float32)

    def normalize_clips(self, clips: np.ndarray) -> np.ndarray:
        """Clips (..., P + C) with poses and controls normalized."""
        c, p = np.asarray(clips), self.pose_dim
        return np.concatenate([self.normalize_pose(c[..., :p]), self.normalize_control(c[..., p:])], axis=-1)

    def denormalize_clips(self, clips: np.ndarray) -> np.ndarray:
        """Clips (..., P + C) back in raw units."""
        c, p = np.asarray(clips), self.pose_dim
        return np.concatenate([self.denormalize_pose(c[..., :p]), self.denormalize_control(c[..., p:])], axis=-1)
