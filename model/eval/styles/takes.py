"""The takes of a prepared file: its overlapping clips put back together, and the training's
(train, val, test) split of them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def spread(n: int, k: int | None) -> np.ndarray:
    """At most ``k`` of ``n`` indices, evenly spread over them (all of them when ``k`` is None)."""
    if k is None or k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))
