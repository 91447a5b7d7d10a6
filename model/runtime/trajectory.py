"""Root trajectory from controls, and world placement of local poses (docs/CONTRACTS.md, API.md).

Heading h: the character faces (X, Z) = (sin h, cos h). ``R(h)·(a, b) = (a cos h + b sin h,
-a sin h + b cos h)`` maps local (lateral, forward) to world (X, Z). A control ``[dx, dz, dr]``
advances the root: ``(X, Z) += R(h)·(dx, dz); h += dr``; dr > 0 turns left (towards +x).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rotate(h: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R(h)·(a, b): local (lateral, forward) -> world (X, Z); broadcasts."""
    c, s = np.cos(h), np.sin(h)
    return a * c + b * s, -a * s + b * c


def integrate(controls: np.ndarray, start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """States after each control: controls (N, 3) -> (N, 3) rows (X, Z, h), h unwrapped.

    Row i is the state after applying controls[0..i] from ``start``.
    """
    u = np.asarray(controls, dtype=np.float64).reshape(-1, 3)
    x, z, h = (float(v) for v in start)
    out = np.empty((u.shape[0], 3), np.float64)
    for i, (dx, dz, dr) in enumerate(u):
        wx, wz = rotate(h, dx, dz)
        x, z, h = x + wx, z + wz, h + dr
        out[i] = (x, z, h)
    return out


def generation_trajectory(last_history_control: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """``trajectory[i]`` = root state (X, Z, h) at generated frame i, float32 (N, 3).

    Integration starts from (0, 0, 0) at the last history frame; its control moves the root into
    frame 0, and control i moves it from frame i to i + 1 (so the last control is not used).
    """
    c = np.asarray(controls, dtype=np.float64).reshape(-1, 3)
    if c.shape[0] == 0:
        return np.empty((0, 3), np.float32)
    steps = np.concatenate([np.asarray(last_history_control, np.float64).reshape(1, 3), c[:-1]])
    return integrate(steps).astype(np.float32)


def clip_trajectory(controls: np.ndarray) -> np.ndarray:
    """Root state (X, Z, h) of every frame of a clip, frame 0 at (0, 0, 0), float64 (T, 3).

    Control t moves the root from frame t to t + 1 (``integrate``); the last control is not used.
    """
    c = np.asarray(controls, dtype=np.float64).reshape(-1, 3)
    return np.concatenate([np.zeros((1, 3)), integrate(c[:-1])]) if len(c) > 1 else np.zeros((len(c), 3))


def history_trajectory(history_controls: np.ndarray) -> np.ndarray:
    """Root state (X, Z, h) of every history frame, the last at (0, 0, 0), float32 (H, 3).

    The frame ``generation_trajectory`` starts from, so history then generated frames form one
    path: the clip's trajectory moved rigidly until its last frame sits at the origin facing +z.
    """
    st = clip_trajectory(history_controls)
    if len(st) == 0:
        return np.zeros((0, 3), np.float32)
    X, Z, h = st[-1]
    x, z = rotate(-h, st[:, 0] - X, st[:, 1] - Z)
    return np.stack([x, z, st[:, 2] - h], axis=1).astype(np.float32)


def controls_from_states(states: np.ndarray) -> np.ndarray:
    """Inverse of ``integrate``: states (N + 1, 3) (X, Z, h) -> controls (N, 3) [dx, dz, dr]."""
    st = np.asarray(states, dtype=np.float64)
    dX, dZ = np.diff(st[:, 0]), np.diff(st[:, 1])
    h = st[:-1, 2]
    dx, dz = rotate(-h, dX, dZ)
    return np.stack([dx, dz, wrap_angle(np.diff(st[:, 2]))], axis=1)


def to_world(poses: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """Place local poses in the world: rotate each joint by h about +y, add (X, 0, Z).

    Args:
        poses: (N, 3J) local poses, joint-major (x, y, z).
        trajectory: (N, 3) rows (X, Z, h).
    Returns:
        (N, 3J) world positions, float32.
    """
    p = np.asarray(poses, dtype=np.float64)
    t = np.asarray(trajectory, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] % 3 or t.shape != (p.shape[0], 3):
        raise ValueError(f"to_world: expected poses (N, 3J) and trajectory (N, 3), got {p.shape}, {t.shape}")
    j = p.reshape(p.shape[0], -1, 3)  # (N, J, 3)
    h = t[:, 2:3]  # (N, 1)
    wx, wz = rotate(h, j[..., 0], j[..., 2])  # (N, J)
    out = np.stack([wx + t[:, 0:1], j[..., 1], wz + t[:, 1:2]], axis=-1)
    return out.reshape(p.shape).astype(np.float32)
