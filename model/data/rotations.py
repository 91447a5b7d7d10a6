"""Slerp resampling of rotational motion, in numpy; the quaternion algebra is `model.runtime.quaternions`.

Rotations are interpolated as quaternions *before* forward kinematics, so a resampled motion
keeps every bone length exactly (interpolating joint positions would shorten bones mid-stride).
"""

from __future__ import annotations

import numpy as np

from model.runtime.quaternions import (  # noqa: F401  (re-exported for the readers)
    forward_kinematics,
    qaxis,
    qconj,
    qmul,
    qnormalize,
    qrot,
    qslerp,
    yaw_quat,
)


def snap_frame_time(dt: np.ndarray) -> np.ndarray:
    """Frame durations written rounded (0.0083333, 0.033332) snapped to 1/integer fps within 1e-4.

    Without this, a 120 fps file written as 0.0083333 s drifts against the 20 fps grid and the
    output frames fall a few microseconds off the source frames.
    """
    dt = np.asarray(dt, dtype=np.float64)
    fps = np.round(1.0 / dt)
    return np.where((fps > 0) & (np.abs(1.0 / (dt * np.maximum(fps, 1.0)) - 1.0) < 1e-4), 1.0 / np.maximum(fps, 1.0), dt)


def resample_times(duration: float, fps: float) -> np.ndarray:
    """Output sample times 0, 1/fps, ... up to `duration` (inclusive within 1e-6 s)."""
    n = int(np.floor(duration * fps + 1e-6)) + 1
    return np.arange(n) / fps


def resample(
    times: np.ndarray, root_pos: np.ndarray, quats: np.ndarray, fps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Resample a rotational motion to `fps`: root positions linearly, rotations by slerp.

    Args:
        times: (F,) increasing source sample times in seconds, times[0] = 0.
        root_pos: (F, 3) root translation.
        quats: (F, J, 4) local joint rotations.
        fps: output frame rate.
    Returns:
        root_pos (T, 3) and quats (T, J, 4) at t = 0, 1/fps, ... <= times[-1].
    """
    t_out = resample_times(float(times[-1] - times[0]), fps) + times[0]  # (T,)
    if len(times) == 1:
        return root_pos[:1].copy(), quats[:1].copy()
    i = np.clip(np.searchsorted(times, t_out, side="right") - 1, 0, len(times) - 2)  # (T,)
    w = np.clip((t_out - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)  # (T,)
    pos = root_pos[i] * (1.0 - w)[:, None] + root_pos[i + 1] * w[:, None]  # (T, 3)
    q = qslerp(quats[i], quats[i + 1], np.broadcast_to(w[:, None], quats[i].shape[:2]))  # (T, J, 4)
    return pos, q
