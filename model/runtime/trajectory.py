"""Root trajectory from controls, and world placement of local poses (docs/CONTRACTS.md, API.md).

The one home of the control convention, for the data pipeline, the runtime, evaluation and the
service. Heading h: the character faces (X, Z) = (sin h, cos h). ``R(h)·(a, b) = (a cos h +
b sin h, -a sin h + b cos h)`` maps local (lateral, forward) to world (X, Z). A control
``[dx, dz, dr]`` advances the root: ``(X, Z) += R(h)·(dx, dz); h += dr``; dr > 0 turns left.
"""

from __future__ import annotations

import re

import numpy as np

CONTROL_DIM = 3  # a control is [dx, dz, dr]
TURNS = ("left", "right")  # the ways dr > 0 may turn a model's character (a manifest's ``dr_positive``)
DR_POSITIVE = "left"  # the convention: dr > 0 turns left, towards +x
CONTROL_SIGN = "dr > 0 turns left (towards +x)"  # the convention in words: GET /model's ``control_sign``


def control_sign_words(dr_positive: str) -> str:
    """The words GET /model states for the convention ``dr_positive`` ("left" or "right")."""
    return CONTROL_SIGN if dr_positive == "left" else "dr > 0 turns right (towards -x)"


def dr_positive_from_words(words: str) -> str:
    """Which way dr > 0 turns ("left" or "right"), read from ``control_sign`` words: a manifest
    that states the convention in words (the shipped bundles do), or GET /model's answer.

    ``"dr > 0 turns left (towards +x)"``, ``"dr < 0 turns left"`` and ``"dr > 0 turns right"`` are
    understood; ValueError naming ``control_sign`` for words that say neither.
    """
    m = re.search(r"dr\s*([<>])\s*0\s+turns\s+(left|right)", words)
    if m is None:
        raise ValueError(f"control_sign: expected 'dr > 0 turns left' or 'dr > 0 turns right', got {words!r}")
    return m.group(2) if m.group(1) == ">" else TURNS[1 - TURNS.index(m.group(2))]


def left_turn_sign(dr_positive: str) -> float:
    """The sign of dr that turns left: +1 when dr > 0 turns left, -1 when it turns right."""
    if dr_positive not in TURNS:
        raise ValueError(f"dr_positive: expected one of {list(TURNS)}, got {dr_positive!r}")
    return 1.0 if dr_positive == "left" else -1.0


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
    u = np.asarray(controls, dtype=np.float64).reshape(-1, CONTROL_DIM)
    x, z, h = (float(v) for v in start)
    heading = h + np.cumsum(u[:, 2])  # (N,) after each control
    before = np.concatenate([[h], heading[:-1]])  # (N,) heading each control is applied in
    wx, wz = rotate(before, u[:, 0], u[:, 1])
    return np.stack([x + np.cumsum(wx), z + np.cumsum(wz), heading], axis=1)


def frame_states(controls: np.ndarray, start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Root state (X, Z, h) of every frame of a clip: controls (T, 3) -> (T, 3) float64.

    Frame 0 is at ``start``; control t moves the root from frame t to t + 1, so the last one is
    not used (docs/CONTRACTS.md).
    """
    u = np.asarray(controls, dtype=np.float64).reshape(-1, CONTROL_DIM)
    if len(u) == 0:
        return np.zeros((0, 3))
    return np.concatenate([np.asarray(start, np.float64).reshape(1, 3), integrate(u[:-1], start)])


def generation_trajectory(last_history_control: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """``trajectory[i]`` = root state (X, Z, h) at generated frame i, float32 (N, 3).

    Integration starts from (0, 0, 0) at the last history frame; its control moves the root into
    frame 0, and control i moves it from frame i to i + 1 (so the last control is not used).
    """
    c = np.asarray(controls, dtype=np.float64).reshape(-1, CONTROL_DIM)
    if c.shape[0] == 0:
        return np.empty((0, 3), np.float32)
    steps = np.concatenate([np.asarray(last_history_control, np.float64).reshape(1, 3), c[:-1]])
    return integrate(steps).astype(np.float32)


class RootTrack:
    """The root state (X, Z, h) of each generated frame, integrated as its controls become known.

    The one place a generation's roots are computed (``GenerationJob`` owns one, for a request or a
    stream alike). Frame 0's root is the last history control applied to the origin (0, 0, 0) at
    the last history frame; frame j's is control j-1 applied to frame j-1's, so a frame's root is
    known once the control before it is. The sums run in order, frame after frame, as
    ``integrate`` runs them, so roots taken in any chunks equal ``generation_trajectory`` bit for
    bit. Holds the controls not yet used and the last state: bounded for a stream of any length.

    Args:
        last_history_control: the raw control (3,) of the last history frame.
    """

    def __init__(self, last_history_control: np.ndarray) -> None:
        self._state = (0.0, 0.0, 0.0)  # (X, Z, h) of the last frame taken; the last history frame's at first
        self._steps: list[np.ndarray] = [np.asarray(last_history_control, np.float32).reshape(CONTROL_DIM)]
        self._last = self._steps[0]  # the last step received: the one held past the end

    def push(self, controls: np.ndarray) -> None:
        """Raw controls (k, 3) of the next generated frames, in order."""
        c = np.asarray(controls, np.float32).reshape(-1, CONTROL_DIM)
        if len(c):
            self._steps.extend(c)
            self._last = c[-1]

    @property
    def known(self) -> int:
        """Frames whose root can be taken now (without holding the last control)."""
        return len(self._steps)

    def take(self, n: int, hold: bool = False) -> np.ndarray:
        """The roots (n, 3) float32 of the next ``n`` frames; ``hold``: past the controls received,
        the last one repeats (a finite request's frames beyond its controls)."""
        assert 0 <= n <= self.known or hold, f"{n} roots from {self.known} known controls"
        steps, self._steps = self._steps[:n], self._steps[n:]
        steps += [self._last] * (n - len(steps))
        if n == 0:
            return np.empty((0, 3), np.float32)
        u = np.asarray(steps, dtype=np.float64)  # (n, 3)
        X, Z, h = self._state
        heading = np.cumsum(np.concatenate([[h], u[:, 2]]))  # (n + 1,): before the first step, then after each
        wx, wz = rotate(heading[:-1], u[:, 0], u[:, 1])
        out = np.stack([np.cumsum(np.concatenate([[X], wx]))[1:], np.cumsum(np.concatenate([[Z], wz]))[1:],
                        heading[1:]], axis=1)  # (n, 3)
        self._state = tuple(float(v) for v in out[-1])
        return out.astype(np.float32)


def history_trajectory(history_controls: np.ndarray) -> np.ndarray:
    """Root state (X, Z, h) of every history frame, the last at (0, 0, 0), float32 (H, 3).

    The frame ``generation_trajectory`` starts from, so history then generated frames form one
    path: the clip's trajectory moved rigidly until its last frame sits at the origin facing +z.
    """
    st = frame_states(history_controls)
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


def step_back(controls: np.ndarray) -> np.ndarray:
    """The controls that undo ``controls`` (..., 3), each seen from the frame it leads to.

    A control (d, dr) takes frame s-1 to frame s; the step back from s to s-1 is
    ``(-R(-dr)·d, -dr)``: the displacement negated and re-expressed in frame s's heading, which is
    dr further turned than frame s-1's.
    """
    c = np.asarray(controls, dtype=np.float64)
    dx, dz = rotate(-c[..., 2], c[..., 0], c[..., 1])
    return np.stack([-dx, -dz, -c[..., 2]], axis=-1)


def reverse_controls(controls: np.ndarray) -> np.ndarray:
    """Controls of the time-reversed motion: (..., n, 3) -> (..., n, 3) float64, raw units.

    Reversed frame k is frame n-1-k; its control is the step back to frame n-2-k
    (``step_back`` of control n-2-k). The last reversed frame has no successor: its control
    repeats the previous one (the clip convention). One control reverses to its own step back.
    """
    c = np.asarray(controls, dtype=np.float64)
    if c.shape[-2] < 2:
        return step_back(c)
    rev = step_back(c[..., -2::-1, :])  # controls n-2 .. 0
    return np.concatenate([rev, rev[..., -1:, :]], axis=-2)


def to_world(poses: np.ndarray, trajectory: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Place local poses in the world: rotate each joint by h about +y, add (X, 0, Z).

    Args:
        poses: (N, 3J) local poses, joint-major (x, y, z).
        trajectory: (N, 3) rows (X, Z, h) (``frame_states`` of a clip's controls).
        dtype: of the result (computed in float64).
    Returns:
        (N, 3J) world positions.
    """
    p = np.asarray(poses, dtype=np.float64)
    t = np.asarray(trajectory, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] % 3 or t.shape != (p.shape[0], 3):
        raise ValueError(f"to_world: expected poses (N, 3J) and trajectory (N, 3), got {p.shape}, {t.shape}")
    j = p.reshape(p.shape[0], -1, 3)  # (N, J, 3)
    h = t[:, 2:3]  # (N, 1)
    wx, wz = rotate(h, j[..., 0], j[..., 2])  # (N, J)
    out = np.stack([wx + t[:, 0:1], j[..., 1], wz + t[:, 1:2]], axis=-1)
    return out.reshape(p.shape).astype(dtype)
