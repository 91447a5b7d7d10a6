"""Unit quaternions (w, x, y, z), slerp resampling and forward kinematics, in numpy.

Rotations are interpolated as quaternions *before* forward kinematics, so a resampled motion
keeps every bone length exactly (interpolating joint positions would shorten bones mid-stride).
"""

from __future__ import annotations

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a*b of quaternions (..., 4); broadcasts."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse of a unit quaternion), (..., 4)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qnormalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4); broadcasts."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def qaxis(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation by `angle` (radians, any shape S) about the named axis 'x', 'y' or 'z' -> (*S, 4)."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(angle / 2)
    q[..., 1 + _AXES[axis.lower()]] = np.sin(angle / 2)
    return q


def qslerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation between unit quaternions a, b (..., 4) at t (...)."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)  # q and -q are the same rotation: take the short way
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-8
    safe = np.where(small, 1.0, sin)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return qnormalize(wa * a + wb * b)


def yaw_quat(angle: np.ndarray) -> np.ndarray:
    """Rotation about +y by `angle` radians (any shape S) -> (*S, 4)."""
    return qaxis("y", angle)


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


def forward_kinematics(
    parents: list[int], offsets: np.ndarray, quats: np.ndarray, root_pos: np.ndarray
) -> np.ndarray:
    """World joint positions from local rotations.

    Args:
        parents: parent index per joint (-1 for joint 0; every parent comes before its child).
        offsets: (J, 3) joint position in its parent's frame (ignored for the root).
        quats: (T, J, 4) local rotations (joint frame relative to its parent's frame).
        root_pos: (T, 3) world position of the root.
    Returns:
        (T, J, 3) world positions.
    """
    n_frames, n_joints = quats.shape[:2]
    world_q = np.empty_like(quats)  # (T, J, 4)
    world_p = np.empty((n_frames, n_joints, 3))  # (T, J, 3)
    for j, p in enumerate(parents):
        if p < 0:
            world_q[:, j] = quats[:, j]
            world_p[:, j] = root_pos
        else:
            world_q[:, j] = qmul(world_q[:, p], quats[:, j])
            world_p[:, j] = world_p[:, p] + qrot(world_q[:, p], offsets[j])
    return world_p
