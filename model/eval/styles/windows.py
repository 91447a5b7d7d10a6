"""The classifier's windows of a sequence and their translation- and heading-invariant features."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Windows of the classifier: 30 frames (1.5 s at 20 fps) every 10 frames; generated (and the
# matching recorded test/validation) windows start SKIP frames after the history.
WINDOW = 30
STRIDE = 10
SKIP = 5


def window_starts(length: int, window: int = WINDOW, stride: int = STRIDE, skip: int = 0) -> np.ndarray:
    """Start frames of the windows of ``window`` frames every ``stride`` frames from ``skip`` on."""
    if length - skip < window:
        return np.zeros(0, np.int64)
    return np.arange(skip, length - window + 1, stride, dtype=np.int64)


def cut_windows(seq: np.ndarray, window: int = WINDOW, stride: int = STRIDE, skip: int = 0) -> np.ndarray:
    """``(T, C)`` -> ``(W, window, C)`` windows (``window_starts``)."""
    seq = np.asarray(seq)
    starts = window_starts(len(seq), window, stride, skip)
    if not len(starts):
        return np.zeros((0, window) + seq.shape[1:], seq.dtype)
    return np.stack([seq[s:s + window] for s in starts])


def body_features(windows: np.ndarray, fps: float) -> np.ndarray:
    """Per-window features of local poses ``(W, n, 3J)``: ``(W, 8J)`` float64.

    The local frame is the root's ground point facing +z (CONTRACTS), so every feature is invariant
    to where the character is and which way it faces, and none reads the root's own motion (which
    the controls impose on generated motion): per joint the mean and standard deviation of its
    local (x, y, z) over the window, and the mean and standard deviation of its local speed (m/s,
    frame differences x fps).
    """
    w = np.asarray(windows, np.float64)
    W, n, P = w.shape
    pos = w.reshape(W, n, P // 3, 3)
    speed = np.linalg.norm(np.diff(pos, axis=1), axis=-1) * fps  # (W, n-1, J)
    return np.concatenate([pos.mean(1).reshape(W, -1), pos.std(1).reshape(W, -1), speed.mean(1), speed.std(1)], axis=1)


def root_features(windows: np.ndarray, fps: float) -> np.ndarray:
    """Per-window root-motion features of controls ``(W, n, 3)``: ``(W, 4)``: mean and std of the
    forward speed (m/s), mean |lateral speed| (m/s), mean |turn rate| (rad/s)."""
    c = np.asarray(windows, np.float64)[:, :-1]  # a window's last control moves out of it
    fwd, lat, turn = c[..., 1] * fps, c[..., 0] * fps, c[..., 2] * fps
    return np.stack([fwd.mean(1), fwd.std(1), np.abs(lat).mean(1), np.abs(turn).mean(1)], axis=1)


FEATURE_SETS = {
    "body": "local joint positions (mean, std), local joint speeds (mean, std) over the window",
    "body+root": "the body features and the root motion from the controls (forward speed mean/std, "
                 "|lateral speed|, |turn rate|)",
}


def features(poses: np.ndarray, controls: np.ndarray | None, fps: float, kind: str = "body") -> np.ndarray:
    """Features of windows: ``poses`` ``(W, n, P)``, ``controls`` ``(W, n, 3)`` (``body+root`` only)."""
    body = body_features(poses, fps)
    if kind == "body":
        return body
    if kind == "body+root":
        return np.concatenate([body, root_features(controls, fps)], axis=1)
    raise ValueError(f"feature set: expected one of {list(FEATURE_SETS)}, got {kind!r}")


@dataclass
class WindowSet:
    """Windows of labelled sequences: poses ``(W, n, P)``, controls ``(W, n, 3)``, labels and the
    row of the sequence list each window came from."""

    poses: np.ndarray
    controls: np.ndarray
    label: np.ndarray  # (W,) int class
    row: np.ndarray  # (W,) index of the sequence


def windows_of(poses: list, controls: list, labels, window: int = WINDOW, stride: int = STRIDE,
               skip: int = 0) -> WindowSet:
    """Cut every sequence ``poses[i]`` ``(T_i, P)`` (with ``controls[i]``) into windows (``cut_windows``)."""
    P = poses[0].shape[1] if poses else 0
    ps = [cut_windows(p, window, stride, skip).reshape(-1, window, P) for p in poses]
    cs = [cut_windows(c, window, stride, skip).reshape(-1, window, 3) for c in controls]
    n = [len(w) for w in ps]  # windows per sequence
    return WindowSet(np.concatenate(ps or [np.zeros((0, window, P))]).astype(np.float32),
                     np.concatenate(cs or [np.zeros((0, window, 3))]).astype(np.float32),
                     np.repeat(np.array([int(labels[i]) for i in range(len(ps))], np.int64), n),
                     np.repeat(np.arange(len(ps), dtype=np.int64), n))
