"""Joint positions -> joint rotations of a skeleton with fixed bone offsets (torch-free).

The rest pose (every rotation identity) faces +z, y up, the character's left at +x: a T-pose
with legs straight down, feet forward, arms straight out and the spine up. A joint with several
children (pelvis, chest) keeps its children's offsets as measured in a frame of that group, so a
rigid group comes back exactly; every other bone keeps its measured length along its rest
direction. Bone lengths are therefore constant by construction. Swing aims each bone at its
child; twist comes from the hip/shoulder lines (spine), the knee's or elbow's bend plane (the
whole limb shares one hinge axis, so knees and elbows bend about one axis) and, where a limb
is straight, from the parent's frame carried along by the smallest swing. The design and its
accuracy are in docs/SERVICE.md ("BVH export").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.runtime.quaternions import qconj, qcontinuous, qfrom_matrix, qmul, qrot
from model.skeleton import Skeleton

UP, DOWN, FORWARD, BACKWARD, LEFT = (np.array(v, np.float64) for v in
                                     ((0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (1, 0, 0)))
LEG_BEND = BACKWARD  # rest direction a knee bends the shin towards
ARM_BEND = FORWARD  # rest direction an elbow bends the forearm towards
STRAIGHT_SIN2 = np.sin(np.radians(15.0)) ** 2  # a limb bent by 15 degrees: its bend plane and the fallback weigh the same
TWIST_EPS = 1e-2  # weight of the carried reference against a clear twist reference
FILLED_WEIGHT = 0.01  # weight of a filled child against an observed one in a group's least squares
_EPS = 1e-9


@dataclass(frozen=True)
class _Limb:
    upper: int  # hip or shoulder
    mid: int | None  # knee or elbow (the upper joint's only child)
    end: int | None  # ankle or wrist (the mid joint's only child)
    bend: np.ndarray  # rest bend direction of the end bone off the upper bone


@dataclass(frozen=True)
class _Topology:
    children: list[list[int]]
    rest_dir: np.ndarray  # (J, 3) rest direction of the bone into each joint (zeros: root, group child)
    group: list[bool]  # joint with several children: offsets measured, rotation by least squares
    limb: list[_Limb | None]  # the limb whose hinge twists each joint (its upper joint and below)
    spine_t: np.ndarray  # (J,) blend of the hip line (0) to the shoulder line (1) for the twist


def _topology(sk: Skeleton) -> _Topology:
    J = sk.num_joints
    children = [[c for c in range(J) if sk.parents[c] == j] for j in range(J)]
    group = [len(c) > 1 for c in children]

    def below(j: int) -> list[int]:
        out = [j]
        for c in children[j]:
            out += below(c)
        return out

    limb: list[_Limb | None] = [None] * J
    rest_dir = np.zeros((J, 3))
    for j in range(1, J):
        rest_dir[j] = UP
    for k, u in enumerate(sk.hips + sk.shoulders):
        is_leg = k < 2
        side = LEFT if k % 2 == 0 else -LEFT
        mid = children[u][0] if len(children[u]) == 1 else None
        end = children[mid][0] if mid is not None and len(children[mid]) == 1 else None
        info = _Limb(u, mid, end, LEG_BEND if is_leg else ARM_BEND)
        for j in below(u):
            limb[j] = info
            if j == u:
                continue
            foot = is_leg and sk.parents[j] in sk.heels
            rest_dir[j] = FORWARD if foot else (DOWN if is_leg else side)
        if not group[sk.parents[u]]:
            rest_dir[u] = DOWN if is_leg else side
    for j in range(1, J):
        if group[sk.parents[j]]:
            rest_dir[j] = 0.0
    depth = np.zeros(J)
    for j in range(1, J):
        depth[j] = depth[sk.parents[j]] + 1
    top = depth[sk.parents[sk.shoulders[0]]]
    spine_t = np.clip(depth / top, 0.0, 1.0) if top > 0 else np.ones(J)
    return _Topology(children, rest_dir, group, limb, spine_t)


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, _EPS), n[..., 0]


def _perp(v: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The part of v (..., 3) perpendicular to unit d (..., 3)."""
    return v - np.sum(v * d, axis=-1, keepdims=True) * d


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (..., 4) taking unit a to unit b (identity where they are opposite)."""
    q = np.concatenate([1.0 + np.sum(a * b, axis=-1, keepdims=True), np.cross(a, b)], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(n > 1e-6, q / np.maximum(n, _EPS), np.array([1.0, 0, 0, 0]))


def _agree(primary: np.ndarray, fallback: np.ndarray, eps: float) -> np.ndarray:
    """A twist reference from ``primary`` (its length is its confidence) turned towards the unit ``fallback``.

    ``primary (primary . fallback) + eps fallback``: the primary's sign is taken from the
    fallback (a knee bent a little forward is a hyperextended knee, not a flipped one), its
    weight falls smoothly to zero where it vanishes or stands across the fallback, and the
    result always has a positive component along the fallback, so it never jumps by 180 degrees.
    """
    return primary * np.sum(primary * fallback, axis=-1, keepdims=True) + eps * fallback


def _frame(axis: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Orthonormal frames (..., 3, 3), columns [axis, ref without its part along axis, axis x ref]."""
    r, _ = _unit(_perp(ref, axis))
    return np.stack([axis, r, np.cross(axis, r)], axis=-1)


def _canonical_frame(sk: Skeleton, top: _Topology, world: np.ndarray, j: int) -> np.ndarray:
    """(N, 3, 3) frame of a group joint: x along its left-right pair of children, y towards the others."""
    kids = top.children[j]
    pair = next(((l, r) for l, r in sk.pairs if l in kids and r in kids), None)
    if pair is None:
        pair = sk.hips if j == 0 else sk.shoulders
    across, _ = _unit(world[:, pair[0]] - world[:, pair[1]])
    rest = [c for c in kids if c not in pair]
    up = np.mean([world[:, c] - world[:, j] for c in rest], axis=0) if rest else np.broadcast_to(UP, across.shape)
    x = across
    y, _ = _unit(_perp(up, x))
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def fit_offsets(skeleton: Skeleton, world: np.ndarray, observed: np.ndarray | None = None) -> np.ndarray:
    """Rest offsets of a skeleton measured on joint positions (medians over frames).

    Args:
        skeleton: the skeleton (parents, left/right pairs, hips, shoulders, heels).
        world: (N, J, 3) joint positions (any rigid placement; metres in this project).
        observed: optional (N, J) bool, the values to measure on (recorded, not generated); a bone
            none of whose frames is observed is measured on every frame.
    Returns:
        (J, 3) offset of each joint from its parent in the rest pose (row 0 zeros).
    """
    w = np.asarray(world, np.float64)
    obs = np.ones(w.shape[:2], bool) if observed is None else np.asarray(observed, bool)
    top = _topology(skeleton)
    off = np.zeros((skeleton.num_joints, 3))

    def frames(joints: list[int]) -> np.ndarray:
        keep = obs[:, joints].all(axis=1)
        return keep if keep.any() else np.ones(len(w), bool)

    for p, kids in enumerate(top.children):
        if top.group[p]:
            F = _canonical_frame(skeleton, top, w, p)  # (N, 3, 3)
            for c in kids:
                keep = frames([p] + kids)
                local = np.einsum("nji,nj->ni", F[keep], w[keep, c] - w[keep, p])  # F^T v, (n, 3)
                off[c] = np.median(local, axis=0)
        else:
            for c in kids:
                keep = frames([p, c])
                off[c] = top.rest_dir[c] * np.median(np.linalg.norm(w[keep, c] - w[keep, p], axis=-1))
    return off


def solve_rotations(skeleton: Skeleton, offsets: np.ndarray, world: np.ndarray,
                    observed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local joint rotations that pose ``offsets`` as close to ``world`` as rigid bones allow.

    Each bone is aimed from its parent's posed position at the observed child (the closest
    point a bone of fixed length can reach); a group joint takes the least-squares rotation of
    its children's offsets (Kabsch). Rotations are continuous in time: every choice is a
    continuous function of the positions, and quaternion signs are made consistent.

    Args:
        skeleton: the skeleton. offsets: (J, 3) rest offsets (``fit_offsets``).
        world: (N, J, 3) joint positions, finite.
        observed: optional (N, J) bool; a group's least squares weighs a filled (not observed)
            child by ``FILLED_WEIGHT``, so the error of a filled joint stays off observed ones.
    Returns:
        root (N, 3): the root joint's positions; quats (N, J, 4): unit quaternions (w, x, y, z)
        of each joint's frame relative to its parent's (the root's relative to the world).
    """
    w = np.asarray(world, np.float64)
    off = np.asarray(offsets, np.float64)
    N, J = w.shape[:2]
    top = _topology(skeleton)
    par = skeleton.parents
    G = np.zeros((N, J, 4))  # world rotation of each joint's frame
    P = np.zeros((N, J, 3))  # posed positions
    hinge: dict[int, np.ndarray] = {}  # limb upper joint -> (N, 3) world hinge axis
    ident = np.broadcast_to(np.array([1.0, 0, 0, 0]), (N, 4))
    rest_len = np.linalg.norm(off, axis=-1)
    weight = np.ones((N, J)) if observed is None else np.where(np.asarray(observed, bool), 1.0, FILLED_WEIGHT)
    for j in range(J):
        Gp = G[:, par[j]] if j else ident
        P[:, j] = w[:, 0] if j == 0 else P[:, par[j]] + qrot(Gp, off[j])
        kids = top.children[j]
        if not kids:
            G[:, j] = Gp  # a leaf turns with its parent
        elif top.group[j]:
            v = w[:, kids] - P[:, j, None]  # (N, K, 3) observed children from the posed joint
            H = np.einsum("nk,ki,nkj->nij", weight[:, kids], off[kids], v)  # (N, 3, 3)
            U, _, Vt = np.linalg.svd(H)
            V = np.swapaxes(Vt, -1, -2)
            D = np.ones((N, 3))
            D[:, 2] = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
            G[:, j] = qfrom_matrix((V * D[:, None, :]) @ np.swapaxes(U, -1, -2))
        else:
            c = kids[0]
            a = top.rest_dir[c] if rest_len[c] < _EPS else off[c] / rest_len[c]
            carried = qrot(Gp, a)  # (N, 3) the bone's direction with no rotation of its own
            d, n = _unit(w[:, c] - P[:, j])
            d = np.where(n[:, None] > _EPS, d, carried)
            limb = top.limb[j]
            if limb is not None:
                if limb.upper == j or limb.upper not in hinge:
                    hinge[limb.upper] = _hinge(top, limb, w, Gp if limb.upper == j else G[:, par[limb.upper]])
                ref, ref0 = hinge[limb.upper], np.cross(a if limb.mid is None else top.rest_dir[limb.mid], limb.bend)
            else:
                t = top.spine_t[j]
                hips, _ = _unit(w[:, skeleton.hips[0]] - w[:, skeleton.hips[1]])
                shoulders, _ = _unit(w[:, skeleton.shoulders[0]] - w[:, skeleton.shoulders[1]])
                ref, ref0 = (1.0 - t) * hips + t * shoulders, LEFT
            ref0 = _perp(ref0, a)
            if np.linalg.norm(ref0) < 1e-6:  # a rest reference along the bone: any perpendicular
                ref0 = np.cross(a, UP if abs(a[1]) < 0.9 else LEFT)
            ref0 = ref0 / np.linalg.norm(ref0)
            fallback = qrot(_swing(carried, d), qrot(Gp, ref0))  # parent's reference, smallest swing
            r = _agree(_perp(ref, d), _unit(_perp(fallback, d))[0], TWIST_EPS)
            A = _frame(a, ref0)  # (3, 3)
            B = _frame(d, r)  # (N, 3, 3)
            G[:, j] = qfrom_matrix(B @ A.T)
    local = np.empty_like(G)
    local[:, 0] = G[:, 0]
    for j in range(1, J):
        local[:, j] = qmul(qconj(G[:, par[j]]), G[:, j])
    return w[:, 0].copy(), qcontinuous(local)


def _hinge(top: _Topology, limb: _Limb, w: np.ndarray, G_above: np.ndarray) -> np.ndarray:
    """(N, 3) world hinge axis of a limb: normal of the upper/lower bone plane, or carried when straight."""
    if limb.mid is None:
        return qrot(G_above, np.cross(top.rest_dir[limb.upper] if top.rest_dir[limb.upper].any() else DOWN, limb.bend))
    a_up = top.rest_dir[limb.mid]
    d1, _ = _unit(w[:, limb.mid] - w[:, limb.upper])
    carried = qrot(G_above, a_up)
    bend_fallback = qrot(_swing(carried, d1), qrot(G_above, limb.bend))  # rest bend, carried by the swing
    bend = _perp(_unit(w[:, limb.end] - w[:, limb.mid])[0], d1) if limb.end is not None else 0.0 * d1
    measured = np.cross(d1, bend)  # (N, 3), length sin(bend angle)
    fallback = _unit(np.cross(d1, _perp(bend_fallback, d1)))[0]
    return _unit(_agree(measured, fallback, STRAIGHT_SIN2))[0]
