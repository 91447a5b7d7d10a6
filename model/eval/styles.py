"""``modiff eval-styles``: does a styled bundle walk in the style it is asked for?

    python -m model.eval.styles --bundle DIR --data FILE.npz --out DIR --seeds 3

On the TEST takes of the training's split (``model.data.clips.split_data(data, (0.8, 0.1, 0.1), 0)``,
by take, stratified by content and style), per style and overall, for ``--seeds`` seeds:

1. **Style accuracy.** A small numpy style classifier (``StyleClassifier``: multinomial logistic
   regression or a one-hidden-layer MLP) on per-window features that are translation- and
   heading-invariant (``body_features``: joint positions in the local frame, their velocities,
   per-joint speed statistics; no root motion, which the controls set). It is trained on recorded
   TRAINING windows only; its kind and L2 weight are chosen on the recorded VALIDATION windows
   (``select_classifier``); the features are standardised on the training windows. Reported: its
   accuracy on recorded test windows (the reference) and on generated windows of each requested
   style (every test take's history and recorded controls, all styles requested from each), with
   confusion matrices (PNG), a shuffled-label control and a variant that also sees the root motion.
2. **Walking speed and cadence per style**, generated (requested style = the take's own) against
   recorded, on the walking takes: speed from the root trajectory (m/s; the controls set it, so it
   equals the recorded speed by construction), cadence from heel contacts (``cadence``: footsteps of
   ``metrics.footstep_onsets`` at ``CADENCE_V_TOL`` cm/s, alternating heels, steps per minute from
   the intervals between steps) and the speed the strides imply (stride length x cadence).
3. **20 s rollouts per style** under a fixed command sequence (walk, turn-left, walk, turn-right;
   ``model.runtime.commands`` at the bundle's fps and control sign, each style at its recorded
   walking speed): cadence in consecutive 5 s windows against the style's recorded cadence, the
   footstep rate of ``long_rollout.rate_check`` and the frames with a bone more than 15% off.
4. **GIFs**: all styles side by side under the same controls, and style changes mid-walk.

Every generation is measured twice: the network's own poses (foot lock off) and with the planted-foot
lock on (``footlock.FootLock`` primed with the history, as ``generate(foot_lock=True)``; what the
service serves when the manifest has ``foot_lock``).
Writes ``report.md``, ``report.json``, ``confusion_*.png``, ``styles_walk.gif``, ``style_change.gif`` and
``styles_recorded.gif`` (the recorded test walks of each style, for reference).
Everything is deterministic for a seed.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from model.eval import metrics as M

log = logging.getLogger(__name__)

# Windows of the classifier: 30 frames (1.5 s at 20 fps) every 10 frames; generated (and the
# matching recorded test/validation) windows start SKIP frames after the history.
WINDOW = 30
STRIDE = 10
SKIP = 5
# Cadence from heel contacts: a footstep starts where a heel's speed falls below CADENCE_V_TOL for
# at least CADENCE_MIN_FRAMES speed samples (metrics.footstep_onsets). On the recorded Bandai walking
# takes of the training split the alternating-step cadence of every style is flat to within 2.5% from
# 15 to 30 cm/s (97.8 masculine .. 135 active steps/min at 20), and the strides it finds imply the root
# speed to within 4%; at 8 cm/s (the data's v_tol^95) the short stances of fast walkers are missed
# (youthful 78 instead of 113 steps/min).
CADENCE_V_TOL = 20.0
CADENCE_MIN_FRAMES = 2
CADENCE_SENSITIVITY = (15.0, 20.0, 25.0)  # recorded cadence reported at these tolerances too
# Targets of the brief.
ACCURACY_RATIO = 0.8  # generated accuracy >= 80% of the recorded test accuracy
SPEED_TOL = 0.15  # generated speed and cadence within +-15% of the recorded
ROLLOUT_TOL = 0.2  # rollout cadence within +-20% of the style's recorded cadence in every window
ROLLOUT_WINDOW_S = 5.0
BONE_OFF = M.BONE_OFF  # a frame is off when some bone is more than 15% off its length
GIF_LIMIT_BYTES = 3_000_000
SEED_STRIDE = 1_000_003  # row seed = (seed0 + k) * SEED_STRIDE + the take's first clip index (protocol.row_seeds)
# The classifier settings tried on the validation windows (kind, L2 weight), simplest first:
# logistic regression from the strongest L2 down, then the MLP. ``select_classifier`` keeps the
# first whose validation balanced accuracy is within SELECT_TOLERANCE of the best (a one-window
# gain on a few hundred validation windows does not buy a bigger model).
CLASSIFIER_GRID = (("logreg", 1e-1), ("logreg", 1e-2), ("logreg", 1e-3), ("mlp", 1e-2), ("mlp", 1e-3))
SELECT_TOLERANCE = 0.005
MLP_HIDDEN = 32
LOGREG_STEPS, LOGREG_LR = 300, 0.05  # full-batch Adam
MLP_STEPS, MLP_LR = 400, 0.01
VARIANTS = ("network", "lock")
VARIANT_LABELS = {"network": "network alone (foot lock off)", "lock": "foot lock on"}
DEFAULT_CHANGES = ("normal:exhausted:80", "elderly:active:80")


# ---------------------------------------------------------------------------------------------
# Takes: the clips of a prepared file put back together


@dataclass
class Takes:
    """Whole takes (contiguous frames of one segment) rebuilt from a file's overlapping clips."""

    poses: list  # (T_i, P) float32 local poses per take
    controls: list  # (T_i, 3) float32 controls per take
    style: np.ndarray  # (n,) str
    content: np.ndarray  # (n,) str ("" where the file has no content labels)
    segment: np.ndarray  # (n,) segment index
    clip: np.ndarray  # (n,) index in the file of the take's first clip (its seed)

    def __len__(self) -> int:
        return len(self.poses)

    def subset(self, keep) -> "Takes":
        keep = np.flatnonzero(np.asarray(keep, bool)) if np.asarray(keep).dtype == bool else np.asarray(keep, int)
        return Takes([self.poses[i] for i in keep], [self.controls[i] for i in keep], self.style[keep],
                     self.content[keep], self.segment[keep], self.clip[keep])

    @property
    def lengths(self) -> np.ndarray:
        return np.array([len(p) for p in self.poses], np.int64)

    @property
    def walking(self) -> np.ndarray:
        """(n,) bool: takes whose content is not a run (every take where the file has no content)."""
        return np.array(["run" not in c for c in self.content], bool)


def assemble_takes(data, index=None) -> Takes:
    """The takes of ``data`` (``PreparedData``) whose clips are at ``index`` (default: all).

    A frame of a take is read from any clip covering it (clips of a take overlap; their frames are
    the take's). Each clip's last control repeats its previous one (CONTRACTS), so a frame's control
    is taken from a clip where it is not the last frame when there is one. A segment whose clips
    leave a gap gives one take per covered run; each take's last control repeats its previous one.
    """
    P = data.skeleton.pose_dim
    index = np.arange(len(data.clips)) if index is None else np.asarray(index, np.int64)
    style = data.style if data.style is not None else np.full(len(data.clips), "", object)
    content = data.content if data.content is not None else np.full(len(data.clips), "", object)
    F = data.clips.shape[1]
    out = {k: [] for k in ("poses", "controls", "style", "content", "segment", "clip")}
    for seg in np.unique(data.segment[index]):
        members = index[data.segment[index] == seg]
        members = members[np.argsort(data.start[members], kind="stable")]
        length = int(max(data.start[i] for i in members)) + F
        poses = np.zeros((length, P), np.float32)
        controls = np.zeros((length, 3), np.float32)
        covered = np.zeros(length, bool)
        inner = np.zeros(length, bool)  # control read from a clip where the frame is not the last
        for i in members:
            s, c = int(data.start[i]), data.clips[i]
            poses[s:s + F] = c[:, :P]
            fresh = ~inner[s:s + F]
            fresh[-1] = fresh[-1] and not covered[s + F - 1]
            controls[s:s + F][fresh] = c[fresh, P:]
            covered[s:s + F] = True
            inner[s:s + F - 1] = True
        edges = np.diff(np.concatenate([[0], covered.astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            ctl = controls[a:b].copy()
            if b - a >= 2:
                ctl[-1] = ctl[-2]
            out["poses"].append(poses[a:b])
            out["controls"].append(ctl)
            out["style"].append(str(style[members[0]]))
            out["content"].append(str(content[members[0]]))
            out["segment"].append(int(seg))
            out["clip"].append(int(members[0]))
    return Takes(out["poses"], out["controls"], np.array(out["style"], dtype=str), np.array(out["content"], dtype=str),
                 np.array(out["segment"], np.int64), np.array(out["clip"], np.int64))


def split_takes(data, fractions=(0.8, 0.1, 0.1), seed: int = 0) -> dict[str, Takes]:
    """The training's (train, val, test) split as takes (``protocol.split_parts``, i.e.
    ``model.data.clips.split_data``: whole takes, stratified by content and style)."""
    from model.eval.protocol import SPLIT_PARTS, split_parts

    parts = split_parts(data, tuple(fractions), seed)
    return {name: assemble_takes(data, idx) for name, idx in zip(SPLIT_PARTS, parts)}


# ---------------------------------------------------------------------------------------------
# Windows and features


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
    """Windows of labelled sequences: poses ``(W, n, P)``, controls ``(W, n, 3)``, labels and
    where each window came from (the row of the sequence list and its start frame)."""

    poses: np.ndarray
    controls: np.ndarray
    label: np.ndarray  # (W,) int class
    row: np.ndarray  # (W,) index of the sequence
    start: np.ndarray  # (W,) start frame in the sequence


def windows_of(poses: list, controls: list, labels, window: int = WINDOW, stride: int = STRIDE,
               skip: int = 0) -> WindowSet:
    """Cut every sequence ``poses[i]`` ``(T_i, P)`` (with ``controls[i]``) into windows."""
    ps, cs, lab, row, st = [], [], [], [], []
    for i, (p, c) in enumerate(zip(poses, controls)):
        starts = window_starts(len(p), window, stride, skip)
        for s in starts:
            ps.append(p[s:s + window])
            cs.append(c[s:s + window])
        lab += [int(labels[i])] * len(starts)
        row += [i] * len(starts)
        st += starts.tolist()
    P = poses[0].shape[1] if poses else 0
    return WindowSet(np.asarray(ps, np.float32).reshape(-1, window, P),
                     np.asarray(cs, np.float32).reshape(-1, window, 3),
                     np.asarray(lab, np.int64), np.asarray(row, np.int64), np.asarray(st, np.int64))


# ---------------------------------------------------------------------------------------------
# The classifier (numpy only)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def _adam(params: list, grad_fn, iters: int, lr: float) -> None:
    """Full-batch Adam on ``params`` (arrays updated in place); ``grad_fn()`` -> their gradients."""
    m = [np.zeros_like(p) for p in params]
    v = [np.zeros_like(p) for p in params]
    b1, b2, eps = 0.9, 0.999, 1e-8
    for t in range(1, iters + 1):
        for p, g, mi, vi in zip(params, grad_fn(), m, v):
            mi *= b1
            mi += (1 - b1) * g
            vi *= b2
            vi += (1 - b2) * g * g
            p -= lr * (mi / (1 - b1**t)) / (np.sqrt(vi / (1 - b2**t)) + eps)


@dataclass
class StyleClassifier:
    """A fitted classifier: standardisation (training mean and std), then logistic regression
    (``kind="logreg"``) or a one-hidden-layer tanh MLP (``"mlp"``)."""

    names: tuple  # class names in label order
    kind: str
    l2: float
    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)
    params: list  # logreg: [W (D, K), b (K,)]; mlp: [W1, b1, W2, b2]
    feature_set: str = "body"

    def logits(self, X: np.ndarray) -> np.ndarray:
        Z = ((np.asarray(X, np.float64) - self.mean) / self.std).astype(np.float32)
        if self.kind == "logreg":
            W, b = self.params
            return Z @ W + b
        W1, b1, W2, b2 = self.params
        return np.tanh(Z @ W1 + b1) @ W2 + b2

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(W,) predicted class of each feature row."""
        if len(X) == 0:
            return np.zeros(0, np.int64)
        return self.logits(X).argmax(axis=1)

    def describe(self) -> dict:
        return {"kind": self.kind, "l2": self.l2, "hidden": MLP_HIDDEN if self.kind == "mlp" else None,
                "features": self.feature_set, "feature_dim": int(len(self.mean)), "classes": list(self.names)}


def fit_classifier(X: np.ndarray, y: np.ndarray, names, kind: str = "logreg", l2: float = 1e-3, seed: int = 0,
                   iters: int | None = None, feature_set: str = "body") -> StyleClassifier:
    """Fit on training features ``X`` ``(N, D)`` and labels ``y`` ``(N,)`` in ``0 .. K-1``.

    Standardised on ``X``; cross-entropy (mean over rows) + ``l2/2 * |W|^2`` by full-batch Adam
    in float32 (logreg: ``LOGREG_STEPS`` steps at ``LOGREG_LR``; mlp: ``MLP_HIDDEN`` tanh units,
    weights drawn from ``default_rng(seed)``, ``MLP_STEPS`` steps at ``MLP_LR``). Deterministic
    for a seed.
    """
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.int64)
    K = len(names)
    if len(X) == 0:
        raise ValueError("classifier: no training windows")
    mean, std = X.mean(0), X.std(0)
    std = np.where(std < 1e-6, 1.0, std)
    Z = ((X - mean) / std).astype(np.float32)
    Y = np.eye(K, dtype=np.float32)[y]
    N, D = Z.shape
    l2_value, l2 = float(l2), np.float32(l2)
    if kind == "logreg":
        W, b = np.zeros((D, K), np.float32), np.zeros(K, np.float32)

        def grads():
            G = (_softmax(Z @ W + b) - Y) / N
            return [Z.T @ G + l2 * W, G.sum(0)]

        _adam([W, b], grads, iters or LOGREG_STEPS, LOGREG_LR)
        params = [W, b]
    elif kind == "mlp":
        rng = np.random.default_rng(seed)
        W1 = (rng.standard_normal((D, MLP_HIDDEN)) / np.sqrt(D)).astype(np.float32)
        b1 = np.zeros(MLP_HIDDEN, np.float32)
        W2 = (rng.standard_normal((MLP_HIDDEN, K)) / np.sqrt(MLP_HIDDEN)).astype(np.float32)
        b2 = np.zeros(K, np.float32)

        def grads():
            H = np.tanh(Z @ W1 + b1)
            G = (_softmax(H @ W2 + b2) - Y) / N
            GH = (G @ W2.T) * (1 - H * H)
            return [Z.T @ GH + l2 * W1, GH.sum(0), H.T @ G + l2 * W2, G.sum(0)]

        _adam([W1, b1, W2, b2], grads, iters or MLP_STEPS, MLP_LR)
        params = [W1, b1, W2, b2]
    else:
        raise ValueError(f"classifier kind: expected logreg or mlp, got {kind!r}")
    return StyleClassifier(tuple(names), kind, l2_value, mean, std, params, feature_set)


def confusion_matrix(y_true, y_pred, k: int) -> np.ndarray:
    """``(k, k)`` counts: row = true class, column = predicted class."""
    cm = np.zeros((k, k), np.int64)
    np.add.at(cm, (np.asarray(y_true, np.int64), np.asarray(y_pred, np.int64)), 1)
    return cm


def accuracy(cm: np.ndarray) -> float:
    """Fraction of all windows classified right; NaN without windows."""
    n = cm.sum()
    return float(np.trace(cm) / n) if n else float("nan")


def recalls(cm: np.ndarray) -> np.ndarray:
    """``(k,)`` accuracy per true class (NaN for a class without windows)."""
    n = cm.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.diag(cm) / np.maximum(n, 1), np.nan)


def balanced_accuracy(cm: np.ndarray) -> float:
    """Mean of the per-class accuracies over the classes that have windows."""
    r = recalls(cm)
    return float(np.nanmean(r)) if np.isfinite(r).any() else float("nan")


def select_classifier(X_train, y_train, X_val, y_val, names, grid=CLASSIFIER_GRID, seed: int = 0,
                      feature_set: str = "body",
                      tolerance: float = SELECT_TOLERANCE) -> tuple[StyleClassifier, list[dict]]:
    """Fit every (kind, L2) of ``grid`` (simplest first) on the training windows and keep the first
    whose balanced accuracy on the validation windows is within ``tolerance`` of the best one.
    Returns the chosen classifier (fitted on the training windows only) and the validation table."""
    fitted, table = [], []
    for kind, l2 in grid:
        clf = fit_classifier(X_train, y_train, names, kind, l2, seed, feature_set=feature_set)
        cm = confusion_matrix(y_val, clf.predict(X_val), len(names))
        table.append({"kind": kind, "l2": l2, "val_accuracy": accuracy(cm),
                      "val_balanced_accuracy": balanced_accuracy(cm), "chosen": False})
        fitted.append(clf)
    scores = np.array([r["val_balanced_accuracy"] for r in table], np.float64)
    scores = np.where(np.isfinite(scores), scores, -1.0)
    pick = int(np.argmax(scores >= scores.max() - tolerance))
    table[pick]["chosen"] = True
    return fitted[pick], table


def shuffled_labels(labels: np.ndarray, rows: np.ndarray, seed: int = 0) -> np.ndarray:
    """The shuffled-label control: the takes' labels permuted among the takes (one label per take:
    ``labels`` per window, ``rows`` the take of each window), so a window keeps its take's shuffled label."""
    rows = np.asarray(rows)
    takes = np.unique(rows)
    take_label = np.array([labels[rows == t][0] for t in takes])
    perm = np.random.default_rng(seed).permutation(len(takes))
    mapping = dict(zip(takes.tolist(), take_label[perm].tolist()))
    return np.array([mapping[r] for r in rows.tolist()], np.int64)


# ---------------------------------------------------------------------------------------------
# Gait: speed, cadence, strides


def root_speed(controls: np.ndarray, fps: float) -> float:
    """Mean horizontal root speed (m/s, skeleton units x fps) of controls ``(T, 3)`` (the last
    control moves out of the sequence and is not counted)."""
    c = np.asarray(controls, np.float64)[:-1]
    return float(np.hypot(c[:, 0], c[:, 1]).mean() * fps) if len(c) else float("nan")


def alternating_steps(speeds: np.ndarray, v_tol: float = CADENCE_V_TOL,
                      min_frames: int = CADENCE_MIN_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """Steps of one sequence from its heel speeds ``(T', H)`` (cm/s, ``metrics.heel_speeds``).

    Footsteps start where ``metrics.footstep_onsets`` says (a run of at least ``min_frames``
    samples below ``v_tol``; a run touching the start is left out). A step is a footstep of the
    other heel than the previous one: a heel that dips below the tolerance twice in one stance, or
    a stance of the other heel that was missed, gives no extra step. Returns ``(sample, heel)`` of
    every step in time order (simultaneous onsets in heel order).
    """
    on = M.footstep_onsets(np.asarray(speeds)[None], v_tol, min_frames)[0]  # (T', H)
    t, h = np.nonzero(on)
    order = np.lexsort((h, t))
    t, h = t[order], h[order]
    keep = np.ones(len(t), bool)
    keep[1:] = h[1:] != h[:-1]
    return t[keep], h[keep]


def steps_in(t: np.ndarray, a: int | None = None, b: int | None = None) -> tuple[int, float]:
    """``(intervals, span in samples)`` of the steps at samples ``t`` inside ``[a, b)``: the number
    of step-to-step intervals and the samples from the first to the last step."""
    t = np.asarray(t)
    if a is not None:
        t = t[(t >= a) & (t < b)]
    if len(t) < 2:
        return 0, 0.0
    return len(t) - 1, float(t[-1] - t[0])


def cadence_from(parts, fps: float) -> float:
    """Steps per minute of ``(intervals, span)`` pairs pooled: 60 fps * sum(intervals) / sum(span);
    NaN when no part has two steps."""
    n = sum(p[0] for p in parts)
    span = sum(p[1] for p in parts)
    return float(60.0 * fps * n / span) if span > 0 else float("nan")


def cadence(speeds: np.ndarray, fps: float, v_tol: float = CADENCE_V_TOL,
            min_frames: int = CADENCE_MIN_FRAMES) -> float:
    """Cadence (steps per minute) of one sequence's heel speeds ``(T', H)``: ``alternating_steps``,
    then 60 / the mean interval between consecutive steps."""
    t, _ = alternating_steps(speeds, v_tol, min_frames)
    return cadence_from([steps_in(t)], fps)


def strides(world: np.ndarray, t: np.ndarray, h: np.ndarray, skeleton) -> np.ndarray:
    """Stride lengths (m): horizontal distance between consecutive steps of the same heel.

    ``world`` ``(T, J, 3)``; ``t``, ``h`` from ``alternating_steps`` on the speeds of ``world``
    (sample t is frames t -> t + 1: the heel is placed at frame t + 1)."""
    out = []
    heels = list(skeleton.heels)
    for k in range(len(heels)):
        frames = t[h == k] + 1
        p = np.asarray(world)[frames, heels[k]][:, [0, 2]]
        out.append(np.linalg.norm(np.diff(p, axis=0), axis=1))
    return np.concatenate(out) if out else np.zeros(0)


@dataclass
class Gait:
    """Speed, cadence and strides of a set of sequences (pooled)."""

    speed: float  # m/s, mean root speed over the sequences' frames
    cadence: float  # steps per minute
    stride: float  # m, mean stride length
    steps: int  # step intervals counted
    seconds: float  # seconds covered

    @property
    def stride_speed(self) -> float:
        """m/s the strides imply: stride length x strides per second (cadence / 120)."""
        return self.stride * self.cadence / 120.0

    def to_dict(self) -> dict:
        return {"speed_m_s": self.speed, "cadence_spm": self.cadence, "stride_m": self.stride,
                "stride_speed_m_s": self.stride_speed, "step_intervals": self.steps, "seconds": self.seconds}


def gait(poses: list, controls: list, skeleton, fps: float, start: int = 0, v_tol: float = CADENCE_V_TOL,
         min_frames: int = CADENCE_MIN_FRAMES) -> Gait:
    """Pooled gait of sequences ``poses[i]`` ``(T_i, P)`` under ``controls[i]``, measured on frames
    ``start - 1 ..`` (with ``start`` = T_h: the generated frames and the seam before them)."""
    parts, strides_, speed_num, speed_den = [], [], 0.0, 0
    a = max(start - 1, 0)
    for p, c in zip(poses, controls):
        world = M.world_positions(np.asarray(p)[None], np.asarray(c)[None])[0]  # (T, J, 3)
        sp = M.heel_speeds(world, skeleton, fps)[a:]
        t, h = alternating_steps(sp, v_tol, min_frames)
        parts.append(steps_in(t))
        strides_.append(strides(world[a:], t, h, skeleton))
        seg = np.asarray(c, np.float64)[a:-1]
        speed_num += float(np.hypot(seg[:, 0], seg[:, 1]).sum() * fps)
        speed_den += len(seg)
    s = np.concatenate(strides_) if strides_ else np.zeros(0)
    return Gait(speed_num / speed_den if speed_den else float("nan"), cadence_from(parts, fps),
                float(s.mean()) if len(s) else float("nan"), int(sum(q[0] for q in parts)),
                float(sum(len(p) - a for p in poses) / fps))


# ---------------------------------------------------------------------------------------------
# Generation


@dataclass
class Generated:
    """Rows generated by ``generate_rows``: per variant the poses ``(T_h + F_i, P)`` (recorded
    history, then the generated frames) and the controls of the same frames."""

    poses: dict  # variant -> list of (T_h + F_i, P)
    controls: list  # (T_h + F_i, 3)
    style: list  # requested style (name) per row
    seed: list
    seconds: float = 0.0


def parse_sampler(text: str | None, manifest):
    """(SamplerSpec or None, frames per step or None) of ``--sampler``: ``default`` (the manifest's),
    ``paper`` (DDPM over the full schedule, 1 frame per step) or ``NAME[:STEPS]``."""
    from model.eval.sources import parse_sampler as parse
    from model.runtime.samplers import SamplerSpec

    if text is None or text == "default":
        return None, None
    if text == "paper":
        return SamplerSpec("ddpm", manifest.schedule.config.steps), 1
    name, steps = parse(text)
    return SamplerSpec(name, steps or manifest.schedule.config.steps), None


def sampler_label(manifest, sampler, frames_per_step) -> str:
    s = sampler or manifest.default_sampler
    k = frames_per_step or manifest.frames_per_step
    own = " (the bundle's default)" if sampler is None else ""
    return f"{s.name}-{s.steps}, {k} frame(s) per step{own}"


def generate_rows(bundle, histories, history_controls, controls, seeds, styles, style_changes=None,
                  sampler=None, frames_per_step=None, batch: int = 256, lock: bool = True) -> Generated:
    """Generate every row (``synthesis.generate_many`` in batches of ``batch`` rows), the network's
    own poses, and, with ``lock``, the same frames with the planted-foot lock on (the manifest's
    thresholds, or the runtime's defaults where it has none), primed with the row's history: what
    ``generate(foot_lock=True)`` returns. The lock only changes the frames given out, never the
    frames the network continues from, so both come from one generation."""
    from model.runtime.footlock import FootLock, FootLockConfig
    from model.runtime.synthesis import generate_many

    m = bundle.manifest
    lock_cfg = m.foot_lock or FootLockConfig()
    n = len(histories)
    style_changes = style_changes or [()] * n
    out = Generated({v: [] for v in (VARIANTS if lock else VARIANTS[:1])}, [], list(styles), list(seeds))
    t0 = time.perf_counter()
    for a in range(0, n, batch):
        sl = slice(a, min(a + batch, n))
        res = generate_many(bundle, histories[sl], history_controls[sl], controls[sl], seeds=list(seeds[sl]),
                            sampler=sampler, frames_per_step=frames_per_step, foot_lock=False, styles=list(styles[sl]),
                            style_changes=list(style_changes[sl]))
        for r, h, hc, c in zip(res, histories[sl], history_controls[sl], controls[sl]):
            F = len(r.frames)
            cc = np.asarray(c, np.float32)[:F]
            out.controls.append(np.concatenate([hc, cc]))
            out.poses["network"].append(np.concatenate([h, r.frames]).astype(np.float32))
            if lock:
                lk = FootLock.after_history(m.skeleton, m.fps, lock_cfg, h, hc, r.frames_per_step)
                out.poses["lock"].append(np.concatenate([h, lk.apply(r.frames, r.trajectory)]).astype(np.float32))
        log.info("generated %d / %d rows (%.0f s)", sl.stop, n, time.perf_counter() - t0)
    out.seconds = time.perf_counter() - t0
    return out


def row_seed(seed0: int, k: int, clip: int) -> int:
    """Seed of sample k of a take whose first clip is ``clip`` (``protocol.row_seeds``'s rule);
    the same for every requested style, so styles are compared on the same noise."""
    return int(((seed0 + k) * SEED_STRIDE + int(clip)) % (2**53))


# ---------------------------------------------------------------------------------------------
# 20 s rollouts under commands


def rollout_commands(frames: int):
    """walk, turn-left, walk, turn-right, a quarter of ``frames`` each (the last takes the rest)."""
    from model.runtime.commands import Command

    q = frames // 4
    return [Command("walk", q), Command("turn-left", q), Command("walk", q), Command("turn-right", frames - 3 * q)]


def style_speeds(train: Takes, fps: float, names) -> dict:
    """Per style the command speeds of its recorded TRAINING walking takes: ``walk`` = median
    forward speed (m/s) of the straight-walk takes (content ``walk``; every walking take where
    there is none), ``turn_rate`` = median |yaw rate| (rad/s) of the turning takes (content with
    ``turn``; the default where there is none); ramps as ``commands.DEFAULT_SPEEDS``. ``"all"``: the
    same over every style (the speeds of the side-by-side GIF)."""
    from model.runtime.commands import DEFAULT_SPEEDS

    out = {}
    for name in list(names) + ["all"]:
        sel = np.ones(len(train), bool) if name == "all" else train.style == name
        walking = sel & train.walking
        straight = walking & (train.content == "walk")
        if not straight.any():
            straight = walking
        turning = walking & np.array(["turn" in c for c in train.content])
        if not straight.any():
            out[name] = DEFAULT_SPEEDS
            continue
        fwd = np.concatenate([c[:-1, 1] for c, k in zip(train.controls, straight) if k]) * fps
        speeds = replace(DEFAULT_SPEEDS, walk=float(np.median(fwd)))
        if turning.any():
            yaw = np.abs(np.concatenate([c[:-1, 2] for c, k in zip(train.controls, turning) if k])) * fps
            speeds = replace(speeds, turn_rate=float(np.median(yaw)))
        out[name] = speeds
    return out


def command_rows(manifest, history_poses, history_controls, commands, speeds):
    """Controls ``(F, 3)`` of ``commands`` at the bundle's fps and control sign, ramped from the
    history's last control (``commands.command_controls``)."""
    from model.runtime.commands import command_controls

    turn = getattr(manifest, "dr_positive", None) or manifest.control_sign  # "left" / the manifest's words
    return command_controls(commands, manifest.fps, turn, start=history_controls[-1], speeds=speeds)


def rollout_measure(poses: list, controls: list, reference: list, skeleton, fps: float, T_h: int,
                    recorded_cadence: float, recorded_onsets: np.ndarray | None, window_s: float = ROLLOUT_WINDOW_S,
                    tolerance: float = ROLLOUT_TOL) -> dict:
    """Cadence per consecutive ``window_s`` window, footstep rate (``long_rollout.rate_check``) and
    bone errors of rollouts ``poses[i]`` ``(T_h + F, P)`` (recorded history first).

    Window w covers generated frames ``[w * n, (w + 1) * n)``, n = window_s * fps (speed sample i of
    the generated part is frames i - 1 -> i). ``reference[i]`` ``(B,)``: recorded bone lengths (cm).
    """
    from model.eval.long_rollout import rate_check

    width = int(round(window_s * fps))
    F = min(len(p) for p in poses) - T_h
    n_windows = F // width
    per_row, onsets, frame_err = [], [], []
    for p, c, ref in zip(poses, controls, reference):
        world = M.world_positions(np.asarray(p)[None], np.asarray(c)[None])[0]
        sp = M.heel_speeds(world, skeleton, fps)[T_h - 1:T_h - 1 + F]  # (F, H): sample i ends at generated frame i
        t, _ = alternating_steps(sp, CADENCE_V_TOL, CADENCE_MIN_FRAMES)
        per_row.append([steps_in(t, w * width, (w + 1) * width) for w in range(n_windows)])
        onsets.append(M.footstep_onsets(sp[None], CADENCE_V_TOL, CADENCE_MIN_FRAMES)[0])
        err, _ = M.frame_bone_errors(np.asarray(p)[None, T_h:T_h + F], np.asarray(ref)[None], skeleton)
        frame_err.append(err[0])
    frame_err = np.stack(frame_err)  # (R, F)
    windows = []
    for w in range(n_windows):
        cad = cadence_from([r[w] for r in per_row], fps)
        rows = [cadence_from([r[w]], fps) for r in per_row]
        ratio = cad / recorded_cadence if recorded_cadence and np.isfinite(recorded_cadence) else float("nan")
        off = frame_err[:, w * width:(w + 1) * width] > BONE_OFF
        windows.append({"start_s": w * window_s, "end_s": (w + 1) * window_s, "cadence_spm": cad,
                        "cadence_spm_per_row": rows, "ratio": ratio,
                        "within": bool(np.isfinite(ratio) and abs(ratio - 1) <= tolerance),
                        "frames_bone_off": int(off.sum()), "frames": int(off.size)})
    out = {"windows": windows,
           "cadence_within_all_windows": bool(windows) and all(w["within"] for w in windows),
           "frames_bone_off": int((frame_err > BONE_OFF).sum()), "frames": int(frame_err.size),
           "bone_worst": float(frame_err.max()) if frame_err.size else float("nan"),
           "no_bone_off": bool((frame_err <= BONE_OFF).all())}
    if recorded_onsets is not None and len(recorded_onsets):
        check = rate_check(recorded_onsets, np.stack(onsets), fps, window_s, window_s, tolerance)
        out["footstep_rate"] = {k: check[k] for k in ("recorded_rate", "whole_rate", "whole_ratio", "window_starts_s",
                                                      "window_rate_mean", "band", "windows_within", "stays_within")}
    return out


# ---------------------------------------------------------------------------------------------
# Figures


def plot_confusion(cm: np.ndarray, names, path: Path, title: str) -> None:
    """A confusion matrix (rows: true/requested style, columns: predicted), counts written in the
    cells, colour = the row's fraction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(names)
    frac = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * k, 1.0 + 0.7 * k), dpi=100)
    ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    for i in range(k):
        for j in range(k):
            ax.text(j, i, str(int(cm[i, j])), ha="center", va="center", fontsize=8,
                    color="white" if frac[i, j] > 0.6 else "black")
    ax.set_xticks(range(k), names, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(k), [f"{n} ({int(s)})" for n, s in zip(names, cm.sum(1))], fontsize=8)
    ax.set_xlabel("predicted style")
    ax.set_ylabel("style (windows)")
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


_YAW, _PITCH = np.radians(35.0), np.radians(20.0)  # the camera of model.eval.animate


def _project(p: np.ndarray, centre: np.ndarray):
    q = p - centre
    x = q[..., 0] * np.cos(_YAW) - q[..., 2] * np.sin(_YAW)
    zc = q[..., 0] * np.sin(_YAW) + q[..., 2] * np.cos(_YAW)
    return x, q[..., 1] * np.cos(_PITCH) - zc * np.sin(_PITCH)


class _Panel:
    """One panel of a GIF: the ground grid (1 m squares), the root's path so far and the skeleton,
    from ``model.eval.animate``'s oblique camera following the root. The artists are made once and
    moved every frame (much faster than redrawing the axes)."""

    def __init__(self, ax, skeleton, title: str, grid: int = 2) -> None:
        ax.set_axis_off()
        ax.set_xlim(-1.1, 1.1)
        ax.set_ylim(-0.55, 1.95)
        ax.set_aspect("equal")
        self.grid_n = grid
        self.grid = [ax.plot([], [], color="0.85", lw=0.5)[0] for _ in range(2 * (2 * grid + 1))]
        self.path = ax.plot([], [], color="tab:orange", lw=0.8)[0]
        self.bones = skeleton.bones()
        self.lines = []
        for _, child in self.bones:
            name = skeleton.joints[child].lower()
            colour = "tab:blue" if "left" in name else "tab:red" if "right" in name else "0.3"
            self.lines.append(ax.plot([], [], color=colour, lw=1.8, solid_capstyle="round")[0])
        ax.text(0.5, 0.97, title, transform=ax.transAxes, fontsize=7, ha="center", va="top")
        self.note = ax.text(0.5, 0.02, "", transform=ax.transAxes, fontsize=5.5, ha="center", va="bottom", color="0.3")

    def update(self, world: np.ndarray, f: int, note: str = "") -> None:
        root = world[:, 0]
        centre = np.array([root[f, 0], 0.0, root[f, 2]])
        k = self.grid_n
        g = np.arange(np.floor(centre[0]) - k, np.floor(centre[0]) + k + 1)
        h = np.arange(np.floor(centre[2]) - k, np.floor(centre[2]) + k + 1)
        lines = [np.stack([np.full_like(h, gx), np.zeros_like(h), h], -1) for gx in g]
        lines += [np.stack([g, np.zeros_like(g), np.full_like(g, gz)], -1) for gz in h]
        for artist, pts in zip(self.grid, lines):
            artist.set_data(*_project(pts, centre))
        self.path.set_data(*_project(np.stack([root[:f + 1, 0], np.zeros(f + 1), root[:f + 1, 2]], -1), centre))
        x, y = _project(world[f], centre)
        for artist, (parent, child) in zip(self.lines, self.bones):
            artist.set_data(x[[parent, child]], y[[parent, child]])
        self.note.set_text(note)


def render_gif(worlds: list, titles: list, skeleton, fps: float, path: Path, notes=None, caption: str = "",
               step: int = 2, panel_in: float = 1.35, dpi: int = 64, limit: int = GIF_LIMIT_BYTES) -> dict:
    """A GIF of ``len(worlds)`` panels in one row, each ``(F, J, 3)`` world positions (root = joint 0),
    every ``step``-th frame (``fps / step`` GIF frames per second). ``notes[p][f]``: a line under
    panel p at frame f. Re-rendered coarser (every other frame again, smaller) until it is under
    ``limit`` bytes. Returns the GIF's frames, size and frame step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    n = len(worlds)
    F = min(len(w) for w in worlds)
    path.parent.mkdir(parents=True, exist_ok=True)
    import textwrap

    lines = textwrap.wrap(caption, max(20, int(panel_in * n * 19))) if caption else []
    top = 0.11 * len(lines) + (0.04 if lines else 0.0)  # inches of caption above the panels
    height = panel_in * 1.14 + top
    for _ in range(4):
        fig, axes = plt.subplots(1, n, figsize=(panel_in * n, height), dpi=dpi, squeeze=False)
        fig.subplots_adjust(0, 0, 1, 1 - top / height, 0, 0)
        if lines:
            fig.suptitle("\n".join(lines), fontsize=6.5, y=0.995, va="top")
        panels = [_Panel(ax, skeleton, titles[p]) for p, ax in enumerate(axes[0])]
        frames = list(range(0, F, step))

        def draw(f, panels=panels):
            for p, panel in enumerate(panels):
                panel.update(worlds[p], f, notes[p][f] if notes else "")
            return []

        anim = FuncAnimation(fig, draw, frames=frames, interval=1000.0 * step / fps)
        anim.save(path, writer=PillowWriter(fps=fps / step))
        plt.close(fig)
        size, used = path.stat().st_size, step
        if size <= limit:
            break
        step, dpi = step * 2, max(40, int(dpi * 0.8))
    return {"file": path.name, "bytes": int(size), "frames": len(frames), "frame_step": used,
            "gif_fps": fps / used, "panels": n}


def _world(poses: np.ndarray, controls: np.ndarray) -> np.ndarray:
    return M.world_positions(np.asarray(poses)[None], np.asarray(controls)[None])[0]


# ---------------------------------------------------------------------------------------------
# The evaluation


@dataclass
class Options:
    seeds: int = 3
    seed0: int = 0
    sampler: str = "default"
    window: int = WINDOW
    stride: int = STRIDE
    skip: int = SKIP
    max_takes: int | None = None  # at most this many test takes (spread over the split)
    max_frames: int | None = None  # at most this many generated frames per test take
    rollout_seconds: float = 20.0
    rollout_window: float = ROLLOUT_WINDOW_S  # seconds of each consecutive cadence window
    rollout_histories: int = 1  # test walking takes per style whose history starts a rollout
    rollout_speeds: str = "style"  # "style": each style at its recorded walking speed; "default": commands' defaults
    gif_frames: int = 160
    gif_step: int = 2
    changes: tuple = DEFAULT_CHANGES
    gifs: bool = True
    batch: int = 256
    grid: tuple = CLASSIFIER_GRID
    fractions: tuple = (0.8, 0.1, 0.1)
    split_seed: int = 0
    extra: dict = field(default_factory=dict)


def _target(generated: float, recorded: float):
    """Generated accuracy >= ACCURACY_RATIO x recorded; None (no verdict) where either is undefined
    or the recorded accuracy is 0 (the classifier does not know the style)."""
    if not (np.isfinite(generated) and np.isfinite(recorded)) or recorded <= 0:
        return None
    return bool(generated >= ACCURACY_RATIO * recorded)


def _yes(x) -> str:
    return "-" if x is None else "yes" if x else "NO"


def _spread(n: int, k: int | None) -> np.ndarray:
    if k is None or k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _mean_std(values) -> dict:
    mean, std = M.mean_std(values)
    return {"mean": mean, "std": std, "per_seed": [float(v) for v in values]}


def evaluate(bundle_dir, data_path, out: Path, opts: Options = Options(), threads: int = 1) -> dict:
    """Run the four measurements and write the figures into ``out``; returns the JSON report."""
    from model.data.dataset import load_prepared
    from model.runtime.bundle import load_bundle

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bundle = load_bundle(bundle_dir, intra_threads=threads)
    m = bundle.manifest
    if m.style is None:
        raise ValueError(f"{bundle_dir}: the bundle has no styles (its manifest has no style section)")
    names = tuple(m.style.names)
    K = len(names)
    data = load_prepared(data_path)
    if data.style is None:
        raise ValueError(f"{data_path}: the data file has no style labels")
    unknown = sorted(set(data.style.tolist()) - set(names))
    if unknown:
        raise ValueError(f"{data_path}: styles {unknown} are not the bundle's ({', '.join(names)})")
    sk, fps, T_h = m.skeleton, m.fps, m.history_frames
    if data.skeleton.joints != sk.joints or abs(data.fps - fps) > 1e-6:
        raise ValueError(f"{data_path}: skeleton/fps ({data.skeleton.name}, {data.fps}) differ from the bundle's "
                         f"({sk.name}, {fps})")
    trained_on = m.training.get("data_file") or ""
    if trained_on and Path(trained_on).name != Path(data_path).name:
        log.warning("the bundle was trained on %s, not %s: the test takes may not be held back", trained_on,
                    Path(data_path).name)
    sampler, k_step = parse_sampler(opts.sampler, m)
    s_label = sampler_label(m, sampler, k_step)
    parts = split_takes(data, opts.fractions, opts.split_seed)
    train, val, test_all = parts["train"], parts["val"], parts["test"]
    label = {n: i for i, n in enumerate(names)}
    lab = lambda t: np.array([label[s] for s in t.style], np.int64)  # noqa: E731
    W, S, skip0 = opts.window, opts.stride, T_h + opts.skip
    log.info("takes: %d train, %d val, %d test; %s", len(train), len(val), len(test_all), s_label)

    # ---- 1. the classifier, on recorded windows
    win = {"train": windows_of(train.poses, train.controls, lab(train), W, S, 0),
           "val": windows_of(val.poses, val.controls, lab(val), W, S, skip0),
           "test": windows_of(test_all.poses, test_all.controls, lab(test_all), W, S, skip0)}
    feats = {fs: {p: features(w.poses, w.controls, fps, fs) for p, w in win.items()} for fs in FEATURE_SETS}
    classifiers, selection = {}, {}
    for fs in FEATURE_SETS:
        clf, table = select_classifier(feats[fs]["train"], win["train"].label, feats[fs]["val"], win["val"].label,
                                       names, opts.grid, opts.seed0, fs)
        classifiers[fs], selection[fs] = clf, table
        chosen = next(r for r in table if r["chosen"])
        log.info("classifier (%s): %s, L2 %g (validation balanced accuracy %.3f, best %.3f)", fs, clf.kind, clf.l2,
                 chosen["val_balanced_accuracy"], max(r["val_balanced_accuracy"] for r in table))
    clf = classifiers["body"]
    cm_rec = {fs: confusion_matrix(win["test"].label, classifiers[fs].predict(feats[fs]["test"]), K)
              for fs in FEATURE_SETS}
    cm_val = confusion_matrix(win["val"].label, clf.predict(feats["body"]["val"]), K)
    control = fit_classifier(feats["body"]["train"], shuffled_labels(win["train"].label, win["train"].row, opts.seed0),
                             names, clf.kind, clf.l2, opts.seed0)
    cm_shuffled = confusion_matrix(win["test"].label, control.predict(feats["body"]["test"]), K)

    # ---- generation from every test history: all styles, recorded controls
    test = test_all.subset(_spread(len(test_all), opts.max_takes))
    test = test.subset(test.lengths >= T_h + 2)
    gen_frames = [len(p) - T_h if opts.max_frames is None else min(len(p) - T_h, opts.max_frames) for p in test.poses]
    hist, hctl, ctl, seeds, styles, src = [], [], [], [], [], []
    for i in range(len(test)):
        p, c, F = test.poses[i], test.controls[i], gen_frames[i]
        for k in range(opts.seeds):
            for s in names:
                hist.append(p[:T_h])
                hctl.append(c[:T_h])
                ctl.append(c[T_h:T_h + F])
                seeds.append(row_seed(opts.seed0, k, test.clip[i]))
                styles.append(s)
                src.append((i, k))
    gen = generate_rows(bundle, hist, hctl, ctl, seeds, styles, sampler=sampler, frames_per_step=k_step,
                        batch=opts.batch)
    src_take = np.array([i for i, _ in src], np.int64)
    src_seed = np.array([k for _, k in src], np.int64)
    req = np.array([label[s] for s in styles], np.int64)
    own = lab(test)[src_take]  # the take's own style per row

    accuracy_report = {}
    cms_gen = {}
    for v in VARIANTS:
        gw = windows_of(gen.poses[v], gen.controls, req, W, S, skip0)
        g_own = own[gw.row]
        g_seed = src_seed[gw.row]
        per = {}
        for fs in FEATURE_SETS:
            pred = classifiers[fs].predict(features(gw.poses, gw.controls, fps, fs))
            per_seed = [confusion_matrix(gw.label[g_seed == k], pred[g_seed == k], K) for k in range(opts.seeds)]
            matched = [confusion_matrix(gw.label[(g_seed == k) & (g_own == gw.label)],
                                        pred[(g_seed == k) & (g_own == gw.label)], K) for k in range(opts.seeds)]
            cross = [confusion_matrix(gw.label[(g_seed == k) & (g_own != gw.label)],
                                      pred[(g_seed == k) & (g_own != gw.label)], K) for k in range(opts.seeds)]
            # where a cross-style request's window went: its requested style or its history's own
            crossed = [(g_seed == k) & (g_own != gw.label) for k in range(opts.seeds)]
            to_own = [float(np.mean(pred[x] == g_own[x])) if x.any() else float("nan") for x in crossed]
            total = np.sum(per_seed, axis=0)
            cms_gen[(v, fs)] = total
            rec_acc = accuracy(cm_rec[fs])
            rec_rec = recalls(cm_rec[fs])
            per_style = {}
            for j, n in enumerate(names):
                vals = [recalls(c)[j] for c in per_seed]
                mean = M.mean_std(vals)[0]
                per_style[n] = {"recorded": float(rec_rec[j]), "recorded_windows": int(cm_rec[fs][j].sum()),
                                "generated": _mean_std(vals), "generated_windows": int(total[j].sum()),
                                "generated_matched": _mean_std([recalls(c)[j] for c in matched]),
                                "generated_cross": _mean_std([recalls(c)[j] for c in cross]),
                                "ratio": mean / rec_rec[j] if rec_rec[j] > 0 else float("nan"),
                                "target_met": _target(mean, rec_rec[j])}
            overall = _mean_std([accuracy(c) for c in per_seed])
            per[fs] = {"recorded": rec_acc, "recorded_windows": int(cm_rec[fs].sum()), "generated": overall,
                       "generated_windows": int(total.sum()),
                       "generated_matched": _mean_std([accuracy(c) for c in matched]),
                       "generated_cross": _mean_std([accuracy(c) for c in cross]),
                       "cross_classified_as_history_style": _mean_std(to_own),
                       "ratio": overall["mean"] / rec_acc if rec_acc > 0 else float("nan"),
                       "target_met": _target(overall["mean"], rec_acc),
                       "per_style": per_style, "confusion_generated": total.tolist(),
                       "confusion_generated_per_seed": [c.tolist() for c in per_seed]}
        accuracy_report[v] = per
    figures = []
    plot_confusion(cm_rec["body"], names, out / "confusion_recorded.png",
                   f"recorded test windows ({W} frames): accuracy {accuracy(cm_rec['body']):.2f}")
    figures.append("confusion_recorded.png")
    for v in VARIANTS:
        name = f"confusion_generated_{v}.png"
        plot_confusion(cms_gen[(v, "body")], names, out / name,
                       f"generated, {VARIANT_LABELS[v]}, {opts.seeds} seed(s): accuracy "
                       f"{accuracy(cms_gen[(v, 'body')]):.2f}")
        figures.append(name)

    # ---- 2. walking speed and cadence per style (requested = the take's own style)
    walk_take = test.walking
    gait_report = {"v_tol_cm_s": CADENCE_V_TOL, "min_frames": CADENCE_MIN_FRAMES, "per_style": {}, "sensitivity": {}}
    rec_cadence = {}
    for j, n in enumerate(names):
        takes = np.flatnonzero(walk_take & (test.style == n))
        rows = [r for r in range(len(req)) if req[r] == j and own[r] == j and walk_take[src_take[r]]]
        if not len(takes):
            gait_report["per_style"][n] = {"takes": 0}
            rec_cadence[n] = float("nan")
            continue
        # recorded: the same frames as generated (the history, then as many frames as were generated)
        rp = [test.poses[i][:T_h + gen_frames[i]] for i in takes]
        rc = [test.controls[i][:T_h + gen_frames[i]] for i in takes]
        rec = gait(rp, rc, sk, fps, T_h)
        rec_cadence[n] = rec.cadence
        entry = {"takes": int(len(takes)), "recorded": rec.to_dict(), "generated": {}}
        gait_report["sensitivity"][n] = {f"{v:g}": gait(rp, rc, sk, fps, T_h, v_tol=v).cadence
                                         for v in CADENCE_SENSITIVITY}
        for v in VARIANTS:
            per_seed = [gait([gen.poses[v][r] for r in rows if src_seed[r] == k],
                             [gen.controls[r] for r in rows if src_seed[r] == k], sk, fps, T_h)
                        for k in range(opts.seeds)]
            g = {key: _mean_std([getattr(x, key) if key != "stride_speed" else x.stride_speed for x in per_seed])
                 for key in ("speed", "cadence", "stride", "stride_speed")}
            ratios = {key: g[key]["mean"] / getattr(rec, key) if getattr(rec, key) else float("nan")
                      for key in ("speed", "cadence", "stride_speed")}
            entry["generated"][v] = {**g, "ratio": ratios,
                                     "speed_within": bool(abs(ratios["speed"] - 1) <= SPEED_TOL),
                                     "cadence_within": bool(np.isfinite(ratios["cadence"]) and
                                                            abs(ratios["cadence"] - 1) <= SPEED_TOL),
                                     "stride_speed_within": bool(np.isfinite(ratios["stride_speed"]) and
                                                                 abs(ratios["stride_speed"] - 1) <= SPEED_TOL)}
        gait_report["per_style"][n] = entry

    # ---- 3. rollouts under commands
    from model.runtime.commands import DEFAULT_SPEEDS

    F_roll = int(round(opts.rollout_seconds * fps))
    speeds = style_speeds(train, fps, names)
    commands = rollout_commands(F_roll)
    r_hist, r_hctl, r_ctl, r_seed, r_style, r_ref, r_from = [], [], [], [], [], [], []
    for n in names:
        cand = np.flatnonzero(walk_take & (test.style == n) & (test.content == "walk"))
        if not len(cand):
            cand = np.flatnonzero(walk_take & (test.style == n))
        if not len(cand):
            cand = np.flatnonzero(walk_take)
        for i in cand[:opts.rollout_histories]:
            p, c = test.poses[i], test.controls[i]
            sp = speeds[n] if opts.rollout_speeds == "style" else DEFAULT_SPEEDS
            u = command_rows(m, p[:T_h], c[:T_h], commands, sp)
            for k in range(opts.seeds):
                r_hist.append(p[:T_h])
                r_hctl.append(c[:T_h])
                r_ctl.append(u)
                r_seed.append(row_seed(opts.seed0, k, test.clip[i]))
                r_style.append(n)
                r_ref.append(M.reference_bone_lengths(p[None], sk)[0])
                r_from.append(int(test.clip[i]))
    roll = generate_rows(bundle, r_hist, r_hctl, r_ctl, r_seed, r_style, sampler=sampler, frames_per_step=k_step,
                         batch=opts.batch)
    rollout_report = {"seconds": opts.rollout_seconds, "frames": F_roll, "window_s": opts.rollout_window,
                      "tolerance": ROLLOUT_TOL, "commands": [[c.name, c.frames] for c in commands],
                      "speeds": opts.rollout_speeds, "per_style": {}}
    for n in names:
        rows = [r for r in range(len(r_style)) if r_style[r] == n]
        takes = np.flatnonzero(walk_take & (test.style == n))
        rec_on = None
        if len(takes):
            n_i = [T_h + gen_frames[i] for i in takes]  # the frames the recorded cadence is measured on
            on = [M.footstep_onsets(M.heel_speeds(_world(test.poses[i][:k], test.controls[i][:k])[None], sk, fps)
                                    [:, T_h - 1:], CADENCE_V_TOL, CADENCE_MIN_FRAMES)[0] for i, k in zip(takes, n_i)]
            rec_on = np.concatenate(on)[None]
        entry = {"history_clips": sorted(set(r_from[r] for r in rows)), "seeds": [r_seed[r] for r in rows],
                 "speed": speeds[n].to_dict() if opts.rollout_speeds == "style" else None,
                 "recorded_cadence_spm": rec_cadence.get(n, float("nan"))}
        for v in VARIANTS:
            entry[v] = rollout_measure([roll.poses[v][r] for r in rows], [roll.controls[r] for r in rows],
                                       [r_ref[r] for r in rows], sk, fps, T_h, rec_cadence.get(n, float("nan")), rec_on,
                                       opts.rollout_window)
        rollout_report["per_style"][n] = entry

    # ---- 4. GIFs
    gifs = {}
    if opts.gifs:
        gifs = _gifs(bundle, test, names, speeds, sampler, k_step, opts, out, T_h, sk, fps)

    report = {
        "model": {"bundle": Path(bundle_dir).name, **dict(m.model), "styles": list(names),
                  "default_style": m.style.default,
                  "ramp_frames": m.style.ramp_frames, "foot_lock_in_manifest": m.foot_lock is not None,
                  "history_frames": T_h},
        "data": {"file": Path(data_path).name, "skeleton": sk.name, "fps": fps,
                 "split": {"fractions": list(opts.fractions), "seed": opts.split_seed,
                           "takes": {"train": len(train), "val": len(val), "test": len(test_all)},
                           "test_takes_generated": len(test), "test_clips": test.clip.tolist()}},
        "sampler": s_label, "seeds": opts.seeds, "seed0": opts.seed0,
        "variants": {v: VARIANT_LABELS[v] + (" (what the service serves)" if (v == "lock") == (m.foot_lock is not None)
                                            else "") for v in VARIANTS},
        "windows": {"frames": W, "stride": S,
                    "generated_start": f"generated frame {opts.skip} (frame {skip0} of the take)"},
        "classifier": {"chosen": clf.describe(), "selection_on_validation": selection["body"],
                       "validation": {"accuracy": accuracy(cm_val), "balanced_accuracy": balanced_accuracy(cm_val),
                                      "windows": int(cm_val.sum())},
                       "training_windows": int(len(win["train"].label)),
                       "body+root": {"chosen": classifiers["body+root"].describe(),
                                     "selection_on_validation": selection["body+root"]},
                       "shuffled_label_control": {"test_accuracy": accuracy(cm_shuffled),
                                                  "chance": 1.0 / K, "confusion": cm_shuffled.tolist()},
                       "confusion_recorded": cm_rec["body"].tolist(),
                       "confusion_recorded_body_root": cm_rec["body+root"].tolist()},
        "accuracy": accuracy_report,
        "gait": gait_report,
        "rollout": rollout_report,
        "gifs": gifs,
        "figures": figures + [g["file"] for g in gifs.values()],
        "targets": {"accuracy_ratio": ACCURACY_RATIO, "speed_cadence_tolerance": SPEED_TOL,
                    "rollout_cadence_tolerance": ROLLOUT_TOL, "bone_off": BONE_OFF, "gif_limit_bytes": GIF_LIMIT_BYTES},
    }
    log.info("done in %.0f s (generation %.0f s + rollouts %.0f s)", time.perf_counter() - t_start, gen.seconds,
             roll.seconds)
    return _clean(report)


def _gifs(bundle, test: Takes, names, speeds, sampler, k_step, opts: Options, out: Path, T_h, sk, fps) -> dict:
    """The side-by-side GIF of every style under the same controls, and the style-change GIF."""
    from model.runtime.commands import Command
    from model.runtime.style import StyleTrack

    m = bundle.manifest
    lock = m.foot_lock is not None  # what the service serves
    variant = "lock" if lock else "network"
    walk = np.flatnonzero(test.walking & (test.style == m.style.default) & (test.content == "walk"))
    if not len(walk):
        walk = np.flatnonzero(test.walking) if test.walking.any() else np.arange(len(test))
    i = int(walk[0])
    p, c = test.poses[i], test.controls[i]
    F = opts.gif_frames
    a = F * 3 // 8
    cmds = [Command("walk", a), Command("turn-left", F // 4), Command("walk", F - a - F // 4)]
    u = command_rows(m, p[:T_h], c[:T_h], cmds, speeds["all"])
    seed = row_seed(opts.seed0, 0, test.clip[i])
    # the recorded test walks of every style, for reference
    worlds, titles, clips = [], [], []
    for n in names:
        own = np.flatnonzero(test.walking & (test.style == n) & (test.content == "walk"))
        own = own if len(own) else np.flatnonzero(test.walking & (test.style == n))
        if len(own):
            k = int(own[0])
            worlds.append(_world(test.poses[k], test.controls[k])[:F])
            titles.append(n)
            clips.append(int(test.clip[k]))
    out_gifs = {}
    if worlds:
        out_gifs["recorded"] = render_gif(worlds, titles, sk, fps, out / "styles_recorded.gif",
                                          caption="recorded test walks of each style (not generated)",
                                          step=opts.gif_step, dpi=80)
        out_gifs["recorded"]["what"] = f"recorded test takes (first clips {clips}), for reference"
    what = f"{VARIANT_LABELS[variant]}, {sampler_label(m, sampler, k_step)}, seed {seed}"
    g = generate_rows(bundle, [p[:T_h]] * len(names), [c[:T_h]] * len(names), [u] * len(names), [seed] * len(names),
                      list(names), sampler=sampler, frames_per_step=k_step, lock=lock)
    worlds = [_world(q, cc)[T_h:] for q, cc in zip(g.poses[variant], g.controls)]
    out_gifs["styles"] = render_gif(worlds, list(names), sk, fps, out / "styles_walk.gif",
                                    caption=f"same history (clip {test.clip[i]}) and controls "
                                            f"{', '.join(f'{x.name} {x.frames}' for x in cmds)} frames; {what}",
                                    step=opts.gif_step, dpi=80)
    out_gifs["styles"]["what"] = what
    # style changes
    changes, titles, notes = [], [], []
    for spec in opts.changes:
        a_, b_, f_ = spec.split(":")
        if a_ not in names or b_ not in names:
            log.warning("style change %s: not this bundle's styles; skipped", spec)
            continue
        changes.append((a_, b_, int(f_)))
    if changes:
        Fc = max(opts.gif_frames, max(f for *_, f in changes) + 2 * m.style.ramp_frames + 20)
        cmds = [Command("walk", Fc)]
        u = command_rows(m, p[:T_h], c[:T_h], cmds, speeds["all"])
        g = generate_rows(bundle, [p[:T_h]] * len(changes), [c[:T_h]] * len(changes), [u] * len(changes),
                          [seed] * len(changes), [x[0] for x in changes], [[(x[2], x[1])] for x in changes],
                          sampler=sampler, frames_per_step=k_step, lock=lock)
        worlds = [_world(q, cc)[T_h:] for q, cc in zip(g.poses[variant], g.controls)]
        for a_, b_, f_ in changes:
            track = StyleTrack(m.style, a_)
            track.set_style(b_, f_)
            w = track.weights(np.arange(Fc))
            ia, ib = names.index(a_), names.index(b_)
            titles.append(f"{a_} -> {b_} at frame {f_}")
            notes.append([f"f {t}: {a_} {w[t, ia]:.0%} / {b_} {w[t, ib]:.0%}" for t in range(Fc)])
        out_gifs["change"] = render_gif(worlds, titles, sk, fps, out / "style_change.gif", notes=notes,
                                        caption=f"walk; change ramps over {m.style.ramp_frames} frames; {what}",
                                        step=opts.gif_step, panel_in=2.2, dpi=72)
        out_gifs["change"]["what"] = what
        out_gifs["change"]["changes"] = [list(x) for x in changes]
    return out_gifs


def _clean(x):
    """JSON-ready: numpy scalars to Python, NaN and inf to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


# ---------------------------------------------------------------------------------------------
# report.md


def _f(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def _ms(d, fmt="{:.2f}", pct=False):
    if d is None or d.get("mean") is None:
        return "-"
    f = (lambda v: f"{100 * v:.0f}%") if pct else (lambda v: fmt.format(v))
    spread = d.get("std") not in (None, 0.0) and len(d.get("per_seed", [])) > 1
    return f(d["mean"]) + (f" ± {f(d['std'])}" if spread else "")


def markdown(r: dict) -> str:
    """report.md: every table row says what was measured (variant, sampler, seeds)."""
    names = r["model"]["styles"]
    seeds, sampler = r["seeds"], r["sampler"]
    c = r["classifier"]
    ch = c["chosen"]
    L = [f"# Styles: {r['model']['bundle']}", "",
         f"Bundle `{r['model']['bundle']}` ({r['model'].get('name', '')}), styles {', '.join(names)} (default "
         f"{r['model']['default_style']}, changes ramp over {r['model']['ramp_frames']} frames); data "
         f"`{r['data']['file']}` ({r['data']['skeleton']}, {r['data']['fps']:g} fps). Split "
         f"`split_data(data, {tuple(r['data']['split']['fractions'])}, seed={r['data']['split']['seed']})`: "
         f"{r['data']['split']['takes']['train']} train / {r['data']['split']['takes']['val']} val / "
         f"{r['data']['split']['takes']['test']} test takes; {r['data']['split']['test_takes_generated']} test takes "
         f"generated from. Sampler: {sampler}; {seeds} seed(s) per take (seed = (seed0 + k) x 1000003 + the take's "
         f"first clip, the same for every requested style). Variants: "
         + "; ".join(f"**{k}** = {v}" for k, v in r["variants"].items()) + ".", "",
         "## 1. Style accuracy", "",
         f"Classifier: {ch['kind']}" + (f" ({ch['hidden']} tanh units)" if ch["hidden"] else "") +
         f", L2 {ch['l2']:g}, on {ch['feature_dim']} features ({FEATURE_SETS[ch['features']]}) of "
         f"{r['windows']['frames']}-frame windows every {r['windows']['stride']} frames, standardised on the "
         f"{c['training_windows']} recorded training windows; chosen on the recorded validation windows (the "
         f"simplest setting within {SELECT_TOLERANCE:g} of the best balanced accuracy; "
         f"{c['validation']['windows']} windows, accuracy {c['validation']['accuracy']:.3f}) among "
         + ", ".join(f"{x['kind']} {x['l2']:g}: {x['val_balanced_accuracy']:.3f}" for x in c["selection_on_validation"])
         + f". Test and generated windows start at {r['windows']['generated_start']}. Generated: every test take's "
         "history and recorded controls, each style requested; *matched* = the requested style is the take's own, "
         "*cross* = another. Target: generated accuracy >= "
         f"{r['targets']['accuracy_ratio']:.0%} of the recorded test accuracy.", ""]
    for v, label in r["variants"].items():
        a = r["accuracy"][v]["body"]
        L += [f"**Generated: {label}; {sampler}; {seeds} seed(s); body features.**", "",
              "| style | recorded test accuracy (windows) | generated accuracy (windows) | ratio | target met | "
              "matched | cross |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for n in names:
            s = a["per_style"][n]
            L.append(f"| {n} | {_f(s['recorded'], '{:.2f}')} ({s['recorded_windows']}) | {_ms(s['generated'])} "
                     f"({s['generated_windows']}) | {_f(s['ratio'])} | {_yes(s['target_met'])} | "
                     f"{_ms(s['generated_matched'])} | {_ms(s['generated_cross'])} |")
        L.append(f"| **all** | {_f(a['recorded'])} ({a['recorded_windows']}) | {_ms(a['generated'])} "
                 f"({a['generated_windows']}) | {_f(a['ratio'])} | {_yes(a['target_met'])} | "
                 f"{_ms(a['generated_matched'])} | {_ms(a['generated_cross'])} |")
        L += ["", f"Cross-style windows classified as the history take's own style: "
                  f"{_ms(a['cross_classified_as_history_style'])}.", ""]
    L += [f"Shuffled-label control (take labels permuted among the training takes, same settings): test accuracy "
          f"{c['shuffled_label_control']['test_accuracy']:.3f} "
          f"(chance {c['shuffled_label_control']['chance']:.3f}).", "",
          f"With the root motion too ({FEATURE_SETS['body+root']}; chosen {c['body+root']['chosen']['kind']} "
          f"{c['body+root']['chosen']['l2']:g}), whose speed and turn the controls set, so a cross-style request "
          "reads partly as its history's style:", "",
          "| body + root features | recorded test | generated, all | matched | cross "
          "| cross read as the history's style |",
          "| --- | --- | --- | --- | --- | --- |"]
    for v, label in r["variants"].items():
        a = r["accuracy"][v]["body+root"]
        L.append(f"| {label} | {_f(a['recorded'])} | {_ms(a['generated'])} | {_ms(a['generated_matched'])} | "
                 f"{_ms(a['generated_cross'])} | {_ms(a['cross_classified_as_history_style'])} |")
    L += ["", "![recorded](confusion_recorded.png) " + " ".join(f"![{v}](confusion_generated_{v}.png)"
                                                               for v in r["variants"]), ""]
    g = r["gait"]
    L += ["## 2. Walking speed and cadence per style", "",
          f"Walking test takes (content without `run`), generated with their own style, history and recorded controls "
          f"({sampler}; {seeds} seed(s), mean ± std over seeds), against the same frames recorded (the generated "
          f"frames and the seam before them). Speed: mean root speed from the root trajectory (m/s); the controls set "
          f"it, so generated = recorded by construction. Cadence: steps per minute from heel contacts "
          f"(`metrics.footstep_onsets`: heel speed below **{g['v_tol_cm_s']:g} cm/s** for >= {g['min_frames']} "
          f"samples), one step per change of heel, 60 / the mean interval between steps. Stride speed: mean "
          f"stride length (same heel, consecutive contacts) x cadence / 120, the speed the feet imply. Target: "
          f"within ±{r['targets']['speed_cadence_tolerance']:.0%}.", "",
          "| style (takes) | variant | speed recorded / generated (m/s) | cadence recorded / generated (steps/min) "
          "| ratio | within | stride speed recorded / generated (m/s) | ratio |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n in names:
        e = g["per_style"][n]
        if not e.get("takes"):
            L.append(f"| {n} (0) | - | - | - | - | - | - | - |")
            continue
        rec = e["recorded"]
        for v in r["variants"]:
            x = e["generated"][v]
            L.append(f"| {n} ({e['takes']}) | {r['variants'][v]} | {_f(rec['speed_m_s'])} / {_ms(x['speed'])} | "
                     f"{_f(rec['cadence_spm'], '{:.0f}')} / {_ms(x['cadence'], '{:.0f}')} | "
                     f"{_f(x['ratio']['cadence'])} | "
                     f"{'yes' if x['cadence_within'] else 'NO'} | {_f(rec['stride_speed_m_s'])} / "
                     f"{_ms(x['stride_speed'])} | {_f(x['ratio']['stride_speed'])} |")
    if g["sensitivity"]:
        L += ["", "Recorded cadence at other tolerances (steps/min, "
              + " / ".join(f"{v:g}" for v in CADENCE_SENSITIVITY)
              + " cm/s): " + "; ".join(f"{n} " + " / ".join(_f(x, '{:.0f}') for x in s.values())
                                        for n, s in g["sensitivity"].items()) + "."]
    ro = r["rollout"]
    speeds_text = ("each style at its recorded walking speed and turn rate (training takes)" if ro["speeds"] == "style"
                   else "the default command speeds")
    L += ["", f"## 3. {ro['seconds']:g} s rollouts per style", "",
          f"From a test walking take's history of each style, commands "
          + ", ".join(f"{a} {b}" for a, b in ro["commands"]) + " frames (`model.runtime.commands` at the bundle's fps "
          f"and control sign; {speeds_text}); "
          f"{sampler}; {seeds} seed(s). Cadence as in 2 in consecutive {ro['window_s']:g} s windows, against the "
          f"style's recorded test cadence (target ±{ro['tolerance']:.0%} in every window); frames with a bone more "
          f"than {r['targets']['bone_off']:.0%} off its recorded length (target: none); footstep rate of "
          "`long_rollout.rate_check` (both heels' footsteps per second at the same tolerance, whole rollout / "
          "recorded).", ""]
    nw = max((len(e["network"]["windows"]) for e in ro["per_style"].values()), default=0)
    head = " | ".join(f"cadence {i * ro['window_s']:g}-{(i + 1) * ro['window_s']:g} s" for i in range(nw))
    L += [f"| style | variant | recorded cadence | {head} | all windows within | frames with a bone > 15% off | "
          "footstep rate ratio |", "| --- | --- | --- | " + "--- | " * nw + "--- | --- | --- |"]
    for n in names:
        e = ro["per_style"][n]
        for v in r["variants"]:
            x = e[v]
            cells = " | ".join(f"{_f(w['cadence_spm'], '{:.0f}')} ({_f(w['ratio'])})" for w in x["windows"])
            fr = x.get("footstep_rate") or {}
            L.append(f"| {n} | {r['variants'][v]} | {_f(e['recorded_cadence_spm'], '{:.0f}')} | {cells} | "
                     f"{'yes' if x['cadence_within_all_windows'] else 'NO'} | {x['frames_bone_off']} / {x['frames']} | "
                     f"{_f(fr.get('whole_ratio'))} |")
    if r["gifs"]:
        L += ["", "## 4. GIFs", ""]
        for key, gi in r["gifs"].items():
            L += [f"![{key}]({gi['file']})", "",
                  f"`{gi['file']}`: {gi['panels']} panel(s), {gi['frames']} frames at {gi['gif_fps']:g} fps, "
                  f"{gi['bytes'] / 1e6:.2f} MB; {gi['what']}.", ""]
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``modiff eval-styles``."""
    parser.add_argument("--bundle", required=True, metavar="DIR", help="a styled bundle (torch-free runtime)")
    parser.add_argument("--data", required=True, metavar="FILE.npz",
                        help="the labelled prepared file it was trained on")
    parser.add_argument("--out", required=True, metavar="REPORT_DIR", help="directory for report.md/.json, PNGs, GIFs")
    parser.add_argument("--seeds", type=int, default=3, help="samples per test take and style (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--sampler", default="default", metavar="default|paper|NAME[:STEPS]",
                        help="sampler (default: the bundle's own)")
    parser.add_argument("--window", type=int, default=WINDOW, help=f"classifier window, frames (default {WINDOW})")
    parser.add_argument("--stride", type=int, default=STRIDE, help=f"window stride, frames (default {STRIDE})")
    parser.add_argument("--skip", type=int, default=SKIP,
                        help=f"generated frames before the first generated window (default {SKIP})")
    parser.add_argument("--max-takes", type=int, default=None, help="generate from at most N test takes")
    parser.add_argument("--max-frames", type=int, default=None, help="generate at most N frames per test take")
    parser.add_argument("--rollout-seconds", type=float, default=20.0, help="rollout length (default 20)")
    parser.add_argument("--rollout-window", type=float, default=ROLLOUT_WINDOW_S,
                        help=f"consecutive cadence windows of the rollout, seconds (default {ROLLOUT_WINDOW_S:g})")
    parser.add_argument("--rollout-histories", type=int, default=1, help="test takes per style starting a rollout")
    parser.add_argument("--rollout-speeds", choices=("style", "default"), default="style",
                        help="command speeds: each style's recorded walking speed (default) or the commands' defaults")
    parser.add_argument("--gif-frames", type=int, default=160, help="frames of the GIFs (default 160)")
    parser.add_argument("--gif-step", type=int, default=2, help="draw every k-th frame in the GIFs (default 2)")
    parser.add_argument("--change", action="append", default=None, metavar="FROM:TO:FRAME",
                        help=f"a style change of the change GIF, repeatable (default {' '.join(DEFAULT_CHANGES)})")
    parser.add_argument("--no-gifs", action="store_true", help="skip the GIFs")
    parser.add_argument("--batch", type=int, default=256, help="rows per generate_many call (default 256)")
    parser.add_argument("--split-seed", type=int, default=0, help="seed of the training's split (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default 1)")


def run(args: argparse.Namespace) -> int:
    try:
        if args.seeds < 1:
            raise ValueError(f"--seeds: expected >= 1, got {args.seeds}")
        opts = Options(seeds=args.seeds, seed0=args.seed, sampler=args.sampler, window=args.window, stride=args.stride,
                       skip=args.skip, max_takes=args.max_takes, max_frames=args.max_frames,
                       rollout_seconds=args.rollout_seconds, rollout_window=args.rollout_window,
                       rollout_histories=args.rollout_histories,
                       rollout_speeds=args.rollout_speeds, gif_frames=args.gif_frames, gif_step=args.gif_step,
                       changes=tuple(args.change) if args.change else DEFAULT_CHANGES, gifs=not args.no_gifs,
                       batch=args.batch, split_seed=args.split_seed)
        report = evaluate(args.bundle, args.data, Path(args.out), opts, threads=args.threads)
    except (OSError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 2
    out = Path(args.out)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    (out / "report.md").write_text(markdown(report), encoding="utf-8")
    a = report["accuracy"]
    num = lambda x: float("nan") if x is None else x  # noqa: E731
    log.info("style accuracy: recorded test %.2f, generated %.2f (network alone) / %.2f (foot lock on); report: %s",
             num(a["network"]["body"]["recorded"]), num(a["network"]["body"]["generated"]["mean"]),
             num(a["lock"]["body"]["generated"]["mean"]), out / "report.md")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.eval.styles", description=__doc__.split("\n\n")[0])
    parser.add_argument("--log-level", default="INFO")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
