"""The MoGlow / Holden representation (docs/CONTRACTS.md, "Units and frames").

World joint positions (T, J, 3) become
- poses (T, 3J): every joint relative to the root's ground projection, rotated so the character
  faces +z (its left is +x), y = 0 at the floor;
- controls (T, 3) = [dx, dz, dr]: the root's ground displacement to the next frame in the current
  local frame, and the heading change (radians, > 0 turns left). The last frame repeats the
  previous control.

The heading comes from the across vector (left hip - right hip) + (left shoulder - right
shoulder): forward = cross(across, up), smoothed over time with a Gaussian (sigma = 1/3 s, the
20-frames-at-60-fps filter of Holden et al. that MoGlow's data uses) so that the sway of hips and
shoulders within a stride does not show up as turning. Positions and controls are computed from
the same heading, so integrating the controls (``model.runtime.trajectory.frame_states``)
reproduces the root path exactly, and ``model.runtime.trajectory.to_world`` the positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.runtime.trajectory import controls_from_states, rotate
from model.skeleton import Skeleton

FACING_SIGMA_S = 1.0 / 3.0  # seconds; Holden's sigma of 20 frames at 60 fps


@dataclass
class Representation:
    """One take in the MoGlow representation.

    poses: (T, 3J) local joint positions, joint-major (x0, y0, z0, x1, ...).
    controls: (T, 3) [dx, dz, dr] per frame.
    root_xz: (T, 2) world (X, Z) of the root's ground projection.
    heading: (T,) world heading h, facing direction (sin h, cos h).
    floor: world height subtracted so that the lowest heel/toe of the take is at y = 0.
    """

    poses: np.ndarray
    controls: np.ndarray
    root_xz: np.ndarray
    heading: np.ndarray
    floor: float


def gaussian_filter1d(x: np.ndarray, sigma: float, axis: int = 0) -> np.ndarray:
    """Gaussian smoothing along `axis` with edge ('nearest') padding, truncated at 4 sigma.

    Matches scipy.ndimage.gaussian_filter1d(mode='nearest') without needing scipy.
    """
    if sigma <= 0:
        return np.array(x, dtype=np.float64)
    radius = int(4.0 * sigma + 0.5)
    k = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (k / sigma) ** 2)
    kernel /= kernel.sum()
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)  # (T, ...)
    padded = np.concatenate([np.repeat(x[:1], radius, 0), x, np.repeat(x[-1:], radius, 0)], 0)
    out = np.zeros_like(x)
    for i, w in enumerate(kernel):
        out += w * padded[i : i + len(x)]
    return np.moveaxis(out, 0, axis)


def facing_heading(positions: np.ndarray, skeleton: Skeleton, fps: float, sigma_s: float = FACING_SIGMA_S) -> np.ndarray:
    """Smoothed world heading h (T,) from hips and shoulders of positions (T, J, 3)."""
    lh, rh = skeleton.hips
    ls, rs = skeleton.shoulders
    across = (positions[:, lh] - positions[:, rh]) + (positions[:, ls] - positions[:, rs])  # (T, 3)
    forward = np.cross(across, np.array([0.0, 1.0, 0.0]))  # (T, 3), horizontal
    forward = forward[:, [0, 2]]  # (T, 2) = (X, Z)
    forward /= np.maximum(np.linalg.norm(forward, axis=1, keepdims=True), 1e-9)
    forward = gaussian_filter1d(forward, sigma_s * fps, axis=0)  # (T, 2)
    return np.arctan2(forward[:, 0], forward[:, 1])  # (sin h, cos h) = (X, Z)


def controls_from_path(root_xz: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Per-frame controls (T, 3) from a root path (T, 2) and headings (T,); the last repeats."""
    n = len(heading)
    controls = np.zeros((n, 3))
    if n < 2:
        return controls
    controls[:-1] = controls_from_states(np.column_stack([root_xz, heading]))
    controls[-1] = controls[-2]
    return controls


def to_representation(positions: np.ndarray, skeleton: Skeleton, fps: float, sigma_s: float = FACING_SIGMA_S) -> Representation:
    """Convert world positions (T, J, 3), metres, y up, into the MoGlow representation."""
    positions = np.asarray(positions, dtype=np.float64)
    feet = list(skeleton.heels) + list(skeleton.toes)
    floor = float(positions[:, feet, 1].min())
    heading = facing_heading(positions, skeleton, fps, sigma_s)  # (T,)
    root_xz = positions[:, 0, [0, 2]]  # (T, 2)
    rel = positions[:, :, [0, 2]] - root_xz[:, None, :]  # (T, J, 2)
    lx, lz = rotate(-heading[:, None], rel[..., 0], rel[..., 1])  # world -> local, (T, J)
    local = np.stack([lx, positions[:, :, 1] - floor, lz], axis=-1)  # (T, J, 3)
    poses = local.reshape(len(positions), -1)  # (T, 3J)
    return Representation(poses, controls_from_path(root_xz, heading), root_xz, heading, floor)
