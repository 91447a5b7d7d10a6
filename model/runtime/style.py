"""Style as a per-frame control: the manifest's ``style`` section and a job's style track.

A styled model takes, beside each frame's control ``[dx, dz, dr]``, K style weights: the
one-hot of the frame's style in ``StyleSpec.names`` order, or during a change a linear blend of
two (a one-hot through the encoder's first linear layer is a learned embedding; a blend of
one-hots is the same blend of embeddings). ``StyleTrack`` gives the weights of every frame a
request reads: the current style, and ramps that start at the frames of its changes.

A ramp of a change at frame f to style B over R = ``ramp_frames`` frames, from the weights A
the track has at frame f (a one-hot, or a blend when it interrupts an earlier ramp):

    w(f + i) = A + min(i / R, 1) (B - A),   i = 0, 1, ...

so frame f still has A, frame f + R is the first with B, and every w sums to 1. R = 0 switches
at frame f. Frames are numbered as the generated frames (0 = the first generated frame); the
history's frames (negative numbers) have the track's initial style.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_STYLE = "normal"  # a manifest's default style when its names include it (else the first name)


class StyleError(ValueError):
    """A style the model cannot take: an unknown name (the message lists the known ones), or any
    style on a model without styles. The CLI and the service answer it as a client error."""


def default_style(names) -> str:
    """The style of a request that names none: ``normal`` when the model has it, else the first."""
    names = tuple(names)
    return DEFAULT_STYLE if DEFAULT_STYLE in names else names[0]


@dataclass(frozen=True)
class StyleSpec:
    """The manifest's ``style`` section: ``{"names": [...], "default": NAME, "ramp_frames": R}``."""

    names: tuple[str, ...]  # style names in one-hot order (the encoder's ``style`` input columns)
    default: str  # the style of a request that names none
    ramp_frames: int  # frames over which a change of style ramps (0: at once)

    def __post_init__(self) -> None:
        if not self.names or not all(isinstance(n, str) and n for n in self.names):
            raise ValueError(f"names: expected a non-empty list of non-empty strings, got {list(self.names)!r}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"names: each style at most once, got {list(self.names)}")
        if self.default not in self.names:
            raise ValueError(f"default: {self.default!r} is not one of the names {list(self.names)}")
        if not isinstance(self.ramp_frames, int) or isinstance(self.ramp_frames, bool) or self.ramp_frames < 0:
            raise ValueError(f"ramp_frames: expected an integer >= 0, got {self.ramp_frames!r}")

    @property
    def width(self) -> int:
        """K, the width of the encoder's ``style`` input."""
        return len(self.names)

    @classmethod
    def from_dict(cls, d: dict) -> "StyleSpec":
        """Parse the manifest section; ValueError naming the field on a problem."""
        if not isinstance(d, dict):
            raise ValueError("expected an object with names, default and ramp_frames")
        names = d.get("names")
        if not isinstance(names, list):
            raise ValueError(f"names: expected a list of style names, got {names!r}")
        names = tuple(names)
        if not names:
            raise ValueError("names: expected at least one style")
        if "ramp_frames" not in d:
            raise ValueError("ramp_frames: missing (frames over which a change of style ramps)")
        return cls(names, d.get("default", default_style(names)), d["ramp_frames"])

    def to_dict(self) -> dict:
        return {"names": list(self.names), "default": self.default, "ramp_frames": self.ramp_frames}

    def one_hot(self, name: str) -> np.ndarray:
        """The weights (K,) float32 of style ``name``; StyleError listing the known names if unknown."""
        if name not in self.names:
            raise StyleError(f"unknown style {name!r} (this model's styles: {', '.join(self.names)})")
        w = np.zeros(self.width, np.float32)
        w[self.names.index(name)] = 1.0
        return w


def no_styles_error(name: str) -> StyleError:
    """The error for a style given to a model without styles."""
    return StyleError(f"style {name!r}: this model has no styles (its bundle was trained without style labels)")


class StyleTrack:
    """Per-frame style weights of one request: an initial style, then changes that ramp.

    Args:
        spec: the manifest's style section (names, default, ramp_frames).
        style: the initial style (None: ``spec.default``); it holds for the history frames too.

    The track keeps only the changes a frame still to be read may need (``forget_before``), so a
    stream of hours with a change a minute holds a few of them.
    """

    def __init__(self, spec: StyleSpec, style: str | None = None) -> None:
        self.spec = spec
        self.ramp_frames = spec.ramp_frames
        self._initial = spec.one_hot(spec.default if style is None else style)  # (K,)
        self._starts: list[int] = []  # frame of each change, non-decreasing
        self._from: list[np.ndarray] = []  # weights at that frame, (K,) each
        self._to: list[np.ndarray] = []  # the new style's one-hot, (K,) each

    def set_style(self, name: str, at_frame: int) -> None:
        """Ramp to style ``name`` from frame ``at_frame`` on (from the weights the track has there).

        Raises StyleError for an unknown name, ValueError for a frame before the last change's.
        """
        target = self.spec.one_hot(name)
        at_frame = int(at_frame)
        if self._starts and at_frame < self._starts[-1]:
            raise ValueError(f"style change at frame {at_frame}: before the previous change (frame {self._starts[-1]})")
        start = self.weights(np.array([at_frame]))[0]  # (K,): the blend where an earlier ramp is
        self._starts.append(at_frame)
        self._from.append(start)
        self._to.append(target)

    def weights(self, frames: np.ndarray) -> np.ndarray:
        """Style weights of ``frames`` (n,) int: (n, K) float32, each row summing to 1."""
        frames = np.asarray(frames, np.int64).reshape(-1)
        out = np.repeat(self._initial[None], len(frames), axis=0)  # (n, K)
        if not self._starts:
            return out
        starts = np.asarray(self._starts)
        k = np.searchsorted(starts, frames, side="right") - 1  # (n,) last change at or before each frame
        hit = k >= 0
        if not hit.any():
            return out
        kk = k[hit]
        since = (frames[hit] - starts[kk]).astype(np.float64)
        alpha = np.ones_like(since) if self.ramp_frames == 0 else np.minimum(since / self.ramp_frames, 1.0)
        a, b = np.stack(self._from)[kk], np.stack(self._to)[kk]  # (h, K)
        out[hit] = (a + alpha[:, None] * (b - a)).astype(np.float32)
        return out

    def forget_before(self, frame: int) -> None:
        """Drop the changes no frame >= ``frame`` reads (a later change has started by then)."""
        drop = int(np.searchsorted(np.asarray(self._starts, np.int64), frame, side="right")) - 1
        if drop > 0:
            del self._starts[:drop], self._from[:drop], self._to[:drop]

    @property
    def changes(self) -> int:
        """Changes held now (bounded by ``forget_before``)."""
        return len(self._starts)
