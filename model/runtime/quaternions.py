"""Unit quaternions (w, x, y, z), rotation matrices and forward kinematics, in numpy (torch-free).

The one quaternion implementation of the project: the readers (`model.data`) and the BVH export
(`model.runtime.joint_rotations`, `model.runtime.bvh_writer`) use it alike.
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


def qmatrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4); columns are the rotated axes."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def qfrom_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) with w >= 0 of rotation matrices (..., 3, 3) (Shepperd's method).

    Each matrix uses the largest of w, x, y, z as pivot, so no branch divides by a small number.
    """
    m = np.asarray(m, dtype=np.float64)
    t = np.stack(
        [
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],  # 4 w^2
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],  # 4 x^2
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],  # 4 y^2
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],  # 4 z^2
        ],
        axis=-1,
    )
    k = np.argmax(t, axis=-1)[..., None]  # (..., 1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(t, k, axis=-1), 1e-300))  # (..., 1) = 4 * pivot
    a, b, c = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    d, e, f = m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    cand = np.stack(
        [
            np.stack([s[..., 0] ** 2 / 4, a, b, c], axis=-1),  # pivot w (all times 4w)
            np.stack([a, s[..., 0] ** 2 / 4, d, e], axis=-1),  # pivot x
            np.stack([b, d, s[..., 0] ** 2 / 4, f], axis=-1),  # pivot y
            np.stack([c, e, f, s[..., 0] ** 2 / 4], axis=-1),  # pivot z
        ],
        axis=-2,
    )  # (..., 4, 4)
    q = np.take_along_axis(cand, k[..., None], axis=-2)[..., 0, :] / s  # (..., 4)
    q = qnormalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def qcontinuous(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 (time) so consecutive quaternions (T, ..., 4) have a positive dot product."""
    q = np.array(q, dtype=np.float64)
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], axis=-1, keepdims=True) < 0
        q[t] = np.where(flip, -q[t], q[t])
    return q
