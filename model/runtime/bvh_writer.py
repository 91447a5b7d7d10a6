"""BVH export: local poses and the root trajectory -> a BVH file (torch-free).

HIERARCHY from the skeleton (its joint names; offsets from ``model.runtime.joint_rotations.fit_offsets``),
MOTION at the bundle's frame rate. Units: centimetres (positions times ``Skeleton.unit_cm``),
y up, the rest pose facing +z; the root carries ``Xposition Yposition Zposition`` in the world
frame (the trajectory's placement, ``model.runtime.trajectory.to_world``) and every joint
three rotation channels in degrees, composed in file order (R = R_first R_second R_third):
``Zrotation Xrotation Yrotation`` (the CMU order), ``Xrotation Zrotation Yrotation`` for the legs
(see ``LEG_ORDER``), each channel unwrapped so that it is continuous in time.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from model.runtime.joint_rotations import FORWARD, fit_offsets, solve_rotations
from model.runtime.quaternions import forward_kinematics, qmatrix
from model.runtime.trajectory import to_world
from model.skeleton import Skeleton

# Rotation channels in file order, R = R_first R_second R_third. The middle angle is the one that
# must stay off +-90 degrees (gimbal lock): a leg bends about x (the knee by up to 150 degrees) and
# swings out about z, so legs put z in the middle; an arm of the T-pose hangs down about z and
# rolls about x, the spine and root bend little about x, so the rest put x in the middle.
EULER_ORDER = "ZXY"
LEG_ORDER = "XZY"
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
END_SITE_FRACTION = 0.4  # End Site of a leaf joint: this fraction of the leaf's bone length
_DIGITS = 4


@dataclass(frozen=True)
class BvhExport:
    """A BVH take and what it was made from (position units of the skeleton, metres here).

    text: the BVH file. offsets: (J, 3) rest offsets. world: (N, J, 3) the positions it
    encodes (local poses placed along the trajectory). posed: (N, J, 3) the positions its
    rotations give by forward kinematics (bone lengths exactly the offsets'). euler: (N, J, 3)
    degrees as written, each joint's in its order of ``orders`` (``rotation_orders``).
    """

    text: str
    offsets: np.ndarray
    world: np.ndarray
    posed: np.ndarray
    euler: np.ndarray
    orders: list[str]

    def position_error(self) -> np.ndarray:
        """(N, J) distance between ``posed`` and ``world`` in position units."""
        return np.linalg.norm(self.posed - self.world, axis=-1)


def _axis_matrix(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about coordinate axis 0, 1 or 2."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(np.shape(angle) + (3, 3))
    b, d = (axis + 1) % 3, (axis + 2) % 3
    m[..., axis, axis] = 1.0
    m[..., b, b], m[..., b, d], m[..., d, b], m[..., d, d] = c, -s, s, c
    return m


def euler_angles(quats: np.ndarray, order: str) -> np.ndarray:
    """Euler angles (T, ..., 3) in radians, in ``order`` (e.g. "ZXY": R = Rz Rx Ry), continuous along axis 0.

    Of the two triples of each rotation, ``(a, b, c)`` and ``(a + pi, pi - b, c + pi)``, each
    frame takes the one nearest the previous frame's, after unwrapping every angle by 2 pi.
    """
    i, j, k = ("XYZ".index(ch) for ch in order.upper())
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # even permutation of x, y, z
    R = qmatrix(np.asarray(quats, np.float64))  # (T, ..., 3, 3)
    b = np.arcsin(np.clip(s * R[..., i, k], -1.0, 1.0))
    a = np.arctan2(-s * R[..., j, k], R[..., k, k])
    c = np.arctan2(-s * R[..., i, j], R[..., i, i])
    locked = np.hypot(R[..., i, i], R[..., i, j]) < 1e-9  # cos b = 0: a and c turn about one axis
    if locked.any():  # put all of it in a: R Rb(b)^T = Ra(a)
        M = R @ np.swapaxes(_axis_matrix(j, b), -1, -2)
        a = np.where(locked, np.arctan2(s * M[..., k, j], M[..., j, j]), a)
        c = np.where(locked, 0.0, c)
    e = np.stack([a, b, c], axis=-1)
    out = np.empty_like(e)
    out[0] = e[0]
    for t in range(1, len(e)):
        prev = out[t - 1]
        best = None
        for cand in (e[t], np.stack([e[t, ..., 0] + np.pi, np.pi - e[t, ..., 1], e[t, ..., 2] + np.pi], axis=-1)):
            cand = cand + 2 * np.pi * np.round((prev - cand) / (2 * np.pi))
            cost = np.abs(cand - prev).sum(axis=-1, keepdims=True)
            best = (cand, cost) if best is None else (np.where(cost < best[1], cand, best[0]), np.minimum(cost, best[1]))
        out[t] = best[0]
    return out


def rotation_orders(skeleton: Skeleton) -> list[str]:
    """Each joint's Euler order: ``LEG_ORDER`` for the hips and every joint below them, else ``EULER_ORDER``."""
    legs = set(skeleton.hips)
    for j, p in enumerate(skeleton.parents):
        if p in legs:
            legs.add(j)
    return [LEG_ORDER if j in legs else EULER_ORDER for j in range(skeleton.num_joints)]


def _clean(v: np.ndarray) -> np.ndarray:
    """Values that would print as -0.0000 become 0."""
    v = np.asarray(v, np.float64)
    return np.where(np.abs(v) < 0.5 * 10.0**-_DIGITS, 0.0, v)


def _fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:.{_DIGITS}f}" for x in _clean(v).reshape(-1))


def bvh_text(skeleton: Skeleton, offsets: np.ndarray, root: np.ndarray, euler_deg: np.ndarray, fps: float,
             orders: list[str]) -> str:
    """The BVH file of a posed skeleton.

    Args:
        skeleton: joint names and parents (the root is joint 0).
        offsets: (J, 3) rest offsets in centimetres. root: (N, 3) root positions in centimetres.
        euler_deg: (N, J, 3) rotation channels in degrees, each joint's in its order.
        fps: frames per second (``Frame Time`` is 1 / fps).
        orders: each joint's rotation channel order (``rotation_orders``).
    Returns:
        The text: joints depth first in skeleton order, every leaf closed by an End Site.
    """
    J = skeleton.num_joints
    children = [[c for c in range(J) if skeleton.parents[c] == j] for j in range(J)]
    feet = set(skeleton.heels) | set(skeleton.toes)
    out = io.StringIO()
    out.write("HIERARCHY\n")
    order: list[int] = []

    def joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        order.append(j)
        head = "ROOT" if j == 0 else "JOINT"
        out.write(f"{pad}{head} {skeleton.joints[j]}\n{pad}{{\n")
        out.write(f"{pad}\tOFFSET {_fmt(offsets[j] if j else np.zeros(3))}\n")
        chans = (POSITION_CHANNELS if j == 0 else ()) + tuple(f"{ch}rotation" for ch in orders[j])
        out.write(f"{pad}\tCHANNELS {len(chans)} {' '.join(chans)}\n")
        for c in children[j]:
            joint(c, depth + 1)
        if not children[j]:
            length = np.linalg.norm(offsets[j])
            direction = FORWARD if j in feet or length == 0 else offsets[j] / length
            out.write(f"{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {_fmt(direction * END_SITE_FRACTION * length)}\n{pad}\t}}\n")
        out.write(f"{pad}}}\n")

    joint(0, 0)
    n = len(root)
    out.write(f"MOTION\nFrames: {n}\nFrame Time: {1.0 / fps:.8f}\n")
    values = np.concatenate([root[:, None, :], euler_deg[:, order]], axis=1).reshape(n, -1)  # (N, 3 + 3J)
    np.savetxt(out, _clean(values), fmt=f"%.{_DIGITS}f")
    return out.getvalue()


def export_bvh(
    skeleton: Skeleton,
    fps: float,
    poses: np.ndarray,
    trajectory: np.ndarray,
    observed: np.ndarray | None = None,
) -> BvhExport:
    """Local poses placed along their trajectory, as a BVH take of ``skeleton``.

    Args:
        skeleton: the bundle's skeleton (``unit_cm`` centimetres per position unit).
        fps: the bundle's frame rate.
        poses: (N, 3J) local poses (API convention: metres, y up, root-relative, facing +z).
        trajectory: (N, 3) root states [X, Z, heading] (``model.runtime.trajectory``).
        observed: optional (N, J) bool, the recorded values (for a generation, the history
            frames): bone offsets are measured on them, and a group's rotation favours them over
            filled values; absent: every value counts as recorded.
    Returns:
        A ``BvhExport`` (the text, offsets and the positions before and after the round trip).
    Raises:
        ValueError: shapes that do not match the skeleton, or a non-finite value.
    """
    p = np.asarray(poses, np.float64)
    t = np.asarray(trajectory, np.float64)
    J = skeleton.num_joints
    if p.ndim != 2 or p.shape[1] != 3 * J or len(p) == 0 or t.shape != (len(p), 3):
        raise ValueError(f"export_bvh: expected poses (N, {3 * J}) and trajectory (N, 3) with N >= 1, "
                         f"got {p.shape} and {t.shape}")
    if not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise ValueError("export_bvh: poses and trajectory must be finite")
    world = to_world(p, t).astype(np.float64).reshape(len(p), J, 3)
    offsets = fit_offsets(skeleton, world, observed)
    root, quats = solve_rotations(skeleton, offsets, world, observed)
    posed = forward_kinematics(list(skeleton.parents), offsets, quats, root)
    orders = rotation_orders(skeleton)
    euler = np.zeros_like(quats[..., :3])
    for order in set(orders):
        js = [j for j, o in enumerate(orders) if o == order]
        euler[:, js] = np.degrees(euler_angles(quats[:, js], order))
    cm = skeleton.unit_cm
    text = bvh_text(skeleton, offsets * cm, root * cm, euler, fps, orders)
    return BvhExport(text, offsets, world, posed, euler, orders)


def poses_to_bvh(skeleton: Skeleton, fps: float, poses: np.ndarray, trajectory: np.ndarray,
                 observed: np.ndarray | None = None) -> str:
    """The BVH text of ``export_bvh`` (the function a client page or script needs)."""
    return export_bvh(skeleton, fps, poses, trajectory, observed).text
