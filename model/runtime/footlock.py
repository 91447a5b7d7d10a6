"""Planted-foot lock: a causal, per-frame clean-up of generated poses (torch-free).

The network's heels do not come fully to rest on contact: they slide at about 10 cm/s while the
recorded ones stay under 4 (docs/EVALUATION.md, "Beyond the paper"). The lock pins a heel where
it touched down, in world coordinates, and bends the leg to reach it: two-bone IK from the hip
(never moved) keeps the thigh and shin at their generated lengths and the knee in its generated
bend plane. The pin keeps a fraction (``slide_fraction``, 0.2) of the generated heel's motion, so
a planted heel rolls and settles by a few millimetres as recorded heels do (1-4 cm/s) instead of
standing frozen; at the seam between two generation steps of several frames (a stream's 4), where
the generated heel jumps as the next step re-plans (twice its speed elsewhere in a stance), the pin
carries on with the heel's last step within the step before. A generated heel that slides on
drags the pin behind it on a leash; when it lifts, the lock lets go and blends back to the
generated heel over a few frames, so nothing jumps.

Causal: frame t's output depends on frames up to t only. It runs where a generation's frames are
given out: ``model.runtime.rollout.GenerationJob`` locks each frame once its root is known
(``FootLock.step``), the same code for a request, a stream, the CLI and the evaluation; a whole
generation gets the same poses at once (``FootLock.apply``). ``lock_config`` decides whether a
request is locked. Only the knees and heels of the legs (and the joints below a heel, the toes, moved with it) are changed; the root, and so the
trajectory, is not.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from model.runtime.trajectory import history_trajectory
from model.skeleton import Skeleton


@dataclass(frozen=True)
class FootLockConfig:
    """Thresholds of the lock, in cm and cm/s (the skeleton's ``unit_cm`` converts)."""

    height_on_cm: float = 8.0  # a heel touches down below this height (planted ankles read 0-8 cm)...
    speed_on_cm_s: float = 50.0  # ... moving slower than this
    lift_off_cm: float = 1.5  # the generated heel rose this far above the pin: the lock lets go
    slide_off_cm: float = 8.0  # a pinned heel follows a generated heel that slid further, this far behind
    slide_fraction: float = 0.2  # a pinned heel keeps this fraction of the generated heel's motion (0: held still)
    blend_frames: int = 6  # frames to blend from the pin back to the generated heel (0.3 s at 20 fps)...
    catch_up_cm_s: float = 30.0  # ... or more, so that the blend adds at most this speed to the heel
    smooth: bool = True  # blend with a smoothstep (no velocity kink) rather than linearly

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FootLockConfig":
        """Parse a manifest's ``foot_lock`` object (absent fields take the defaults); ValueError
        naming the field on an unknown key or a negative value."""
        if not isinstance(d, dict):
            raise ValueError(f"expected an object of {sorted(cls.__dataclass_fields__)}, got {d!r}")
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}; expected some of {sorted(cls.__dataclass_fields__)}")
        out = {}
        for k, v in d.items():
            kind = type(getattr(cls, k))
            number = int if kind is int else (int, float)
            if isinstance(v, bool) != (kind is bool) or not isinstance(v, number) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{k}: expected a finite non-negative {kind.__name__}, got {v!r}")
            out[k] = kind(v)
        if out.get("slide_fraction", 0.0) > 1.0:
            raise ValueError(f"slide_fraction: expected a fraction in [0, 1], got {out['slide_fraction']!r}")
        return cls(**out)


def lock_config(bundle: FootLockConfig | None, asked: bool | None) -> FootLockConfig | None:
    """The thresholds a request is locked with, or None (no lock): ``asked`` None takes the
    bundle's choice (its manifest's ``foot_lock``, None when off), True the bundle's thresholds (or
    the defaults), False none."""
    if asked is None:
        return bundle
    return (bundle or FootLockConfig()) if asked else None


_EPS = 1e-9
Vec = tuple[float, float, float]


def _sub(u: Vec, v: Vec) -> Vec:
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def _dot(u: Vec, v: Vec) -> float:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _below(parents, joint: int) -> tuple[int, ...]:
    """Every joint below ``joint`` in the tree (its children, theirs, ...)."""
    out: list[int] = []
    for j, parent in enumerate(parents):
        k = parent
        while k >= 0 and k != joint:
            k = parents[k]
        if k == joint and j != joint:
            out.append(j)
    return tuple(out)


def _two_bone(hip: Vec, knee: Vec, ankle: Vec, target: Vec) -> tuple[Vec, Vec]:
    """Knee and ankle that put the ankle at ``target`` (as near as the leg reaches), thigh and shin
    lengths as in (hip, knee, ankle), the knee in the plane of the generated bend. Plain floats:
    it runs for every frame a locked generation gives out (the service's on its worker thread)."""
    hk, ka, to = _sub(knee, hip), _sub(ankle, knee), _sub(target, hip)
    a, b, d = math.sqrt(_dot(hk, hk)), math.sqrt(_dot(ka, ka)), math.sqrt(_dot(to, to))
    if d < _EPS or a < _EPS or b < _EPS:
        return knee, ankle
    u = (to[0] / d, to[1] / d, to[2] / d)
    d = min(max(d, abs(a - b) + 1e-6), a + b - 1e-6)  # reachable distance
    end = (hip[0] + u[0] * d, hip[1] + u[1] * d, hip[2] + u[2] * d)
    x = (a * a - b * b + d * d) / (2.0 * d)  # knee's distance along the hip-ankle line
    r = math.sqrt(max(a * a - x * x, 0.0))
    for off in (hk, _sub(ankle, hip)):  # the generated bend, off the line (a straight leg: the ankle's side)
        t = _dot(off, u)
        side = (off[0] - t * u[0], off[1] - t * u[1], off[2] - t * u[2])
        n = math.sqrt(_dot(side, side))
        if n >= _EPS:
            return tuple(hip[i] + x * u[i] + r * side[i] / n for i in range(3)), end
    return knee, end


class _Heel:
    """One heel's lock state, world coordinates (skeleton units)."""

    __slots__ = ("prev", "pin", "offset", "blend", "frames", "slide")

    def __init__(self) -> None:
        self.prev: tuple[float, float] | None = None  # generated heel (x, z) in the last frame
        self.pin: Vec | None = None  # pinned heel, None: not locked
        self.offset: Vec = (0.0, 0.0, 0.0)  # output - generated heel when the lock let go
        self.blend = 0  # blend frames left
        self.frames = 1  # frames of the current blend
        self.slide = (0.0, 0.0)  # the generated heel's last step (x, z) within a generation step


class FootLock:
    """The lock's state for one motion (a request or a stream): feed frames in order.
    ``frames_per_step``: the generation's frames per step; the changed frames 0, k, 2k, ... begin
    its steps (with k = 1 every frame does, and there are no seams to step over)."""

    def __init__(self, skeleton: Skeleton, fps: float, config: FootLockConfig | None = None,
                 frames_per_step: int = 1) -> None:
        self.cfg = config or FootLockConfig()
        self.frames_per_step = int(frames_per_step)
        self._generated = 0  # frames changed so far: where the generation's steps begin
        self.fps = float(fps)
        self.unit = float(skeleton.unit_cm)
        self.legs = []  # (hip, knee, heel, the joints below the heel) per heel
        for heel in skeleton.heels:
            knee = skeleton.parents[heel]
            hip = skeleton.parents[knee] if knee >= 0 else -1
            if knee <= 0 or hip <= 0:
                raise ValueError(f"foot lock: heel {skeleton.joints[heel]} is not the end of a hip-knee-heel chain")
            self.legs.append((hip, knee, heel, _below(skeleton.parents, heel)))
        self._heels = [_Heel() for _ in self.legs]

    def _target(self, st: _Heel, p: Vec, seam: bool = False) -> Vec | None:
        """Advance one heel by a frame (its generated world position ``p``); where it must go, or
        None where the generated heel stays."""
        c, unit = self.cfg, self.unit
        prev, st.prev = st.prev, (p[0], p[2])
        speed = math.hypot(p[0] - prev[0], p[2] - prev[1]) * unit * self.fps if prev is not None else math.inf
        if st.pin is not None:
            pin = st.pin
            if (p[1] - pin[1]) * unit <= c.lift_off_cm:  # still down: held, on a leash of slide_off_cm
                if c.slide_fraction > 0.0 and prev is not None:  # ... keeping a fraction of the generated slide
                    if not seam:
                        st.slide = (p[0] - prev[0], p[2] - prev[1])
                    f, (dx, dz) = c.slide_fraction, st.slide
                    st.pin = pin = (pin[0] + f * dx, pin[1], pin[2] + f * dz)
                dx, dz = p[0] - pin[0], p[2] - pin[2]
                slid_cm = math.hypot(dx, dz) * unit
                if slid_cm > c.slide_off_cm:  # the generated heel slid further: drag the pin behind it
                    k = 1.0 - c.slide_off_cm / slid_cm
                    st.pin = pin = (pin[0] + k * dx, pin[1], pin[2] + k * dz)
                return pin
            # lifts off: let go and blend back to the generated heel, no faster than catch_up_cm_s
            st.offset, st.pin = _sub(pin, p), None
            gap_cm = math.sqrt(_dot(st.offset, st.offset)) * unit
            st.blend = st.frames = max(c.blend_frames, math.ceil(gap_cm * self.fps / max(c.catch_up_cm_s, _EPS)))
        out = None
        if st.blend > 0:  # blending from the released pin back to the generated heel
            x = st.blend / (st.frames + 1)
            w = x * x * (3.0 - 2.0 * x) if c.smooth else x
            out = (p[0] + st.offset[0] * w, p[1] + st.offset[1] * w, p[2] + st.offset[2] * w)
            st.blend -= 1
        elif p[1] * unit < c.height_on_cm and speed < c.speed_on_cm_s:  # touches down: pin it where it is
            st.pin, st.slide = p, (0.0, 0.0)  # (never while blending: a heel that slid away catches up before it is pinned again)
        return out

    def observe(self, pose: np.ndarray, root: np.ndarray) -> None:
        """Take a frame that is not changed (the request's history) into the state."""
        self.step(pose, root, change=False)

    def step(self, pose: np.ndarray, root: np.ndarray, change: bool = True) -> np.ndarray:
        """The locked pose (P,) of the next frame: ``pose`` (P,) local, ``root`` (X, Z, heading)."""
        q = np.asarray(pose)
        v = q.tolist()
        X, Z, h = (float(r) for r in root)
        cos_h, sin_h = math.cos(h), math.sin(h)

        def world(j: int) -> Vec:  # trajectory.to_world for one joint
            x, y, z = v[3 * j:3 * j + 3]
            return (x * cos_h + z * sin_h + X, y, -x * sin_h + z * cos_h + Z)

        out = None
        seam = change and self.frames_per_step > 1 and self._generated % self.frames_per_step == 0
        if change:
            self._generated += 1
        for (hip, knee, heel, below), st in zip(self.legs, self._heels):
            p = world(heel)
            target = self._target(st, p, seam)
            if target is None or not change or max(abs(t - w) for t, w in zip(target, p)) < 1e-9:
                continue
            k, a = _two_bone(world(hip), world(knee), p, target)
            if out is None:
                out = q.astype(np.float64)
            for j, w in ((knee, k), (heel, a)):  # world -> local: undo the root's move and turn
                dx, dz = w[0] - X, w[2] - Z
                out[3 * j:3 * j + 3] = (dx * cos_h - dz * sin_h, w[1], dx * sin_h + dz * cos_h)
            if below:  # the toes go with the heel (a rigid move), so the foot keeps its length
                mx, my, mz = a[0] - p[0], a[1] - p[1], a[2] - p[2]
                move = (mx * cos_h - mz * sin_h, my, mx * sin_h + mz * cos_h)
                for j in below:
                    out[3 * j:3 * j + 3] += move
        return q.copy() if out is None else out.astype(q.dtype)

    def apply(self, poses: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
        """``step`` over frames (N, P) with their roots (N, 3); returns the locked poses (N, P)."""
        poses = np.asarray(poses)
        return np.stack([self.step(p, r) for p, r in zip(poses, trajectory)]) if len(poses) else poses.copy()

    @classmethod
    def after_history(cls, skeleton: Skeleton, fps: float, config: FootLockConfig, history_poses: np.ndarray,
                      history_controls: np.ndarray, frames_per_step: int = 1) -> "FootLock":
        """A lock that has seen a request's history (poses (H, P), controls (H, 3)), placed as
        ``history_trajectory`` places it: the generated frames' roots then follow from
        ``generation_trajectory``, so a heel planted at the end of the history stays pinned."""
        lock = cls(skeleton, fps, config, frames_per_step)
        for p, r in zip(np.asarray(history_poses), history_trajectory(history_controls)):
            lock.observe(p, r)
        return lock
