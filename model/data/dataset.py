"""The prepared data file of `modiff prepare` (CONTRACTS "Prepared data file"): save and load."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.skeleton import Skeleton


@dataclass
class PreparedData:
    """Clips and their provenance.

    clips: (N, F, 3J + 3) float32, poses then controls [dx, dz, dr].
    skeleton: the clips' skeleton. fps: frame rate (20.0).
    source: (N,) source file name of each clip. segment: (N,) contiguous take index.
    start: (N,) first frame of each clip inside its segment.
    licence: terms of the source data ("" = not recorded); stored as an optional 0-d str
    `licence` (an addition to CONTRACTS that training copies into the bundle manifest).
    style, content: (N,) per-clip style and content labels (e.g. "elderly", "walk-turn-left"),
    or None for data without them; stored as optional str arrays `style` and `content`.
    """

    clips: np.ndarray
    skeleton: Skeleton
    fps: float
    source: np.ndarray
    segment: np.ndarray
    start: np.ndarray
    licence: str = ""
    style: np.ndarray | None = None
    content: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.clips)
        if self.clips.ndim != 3 or self.clips.shape[-1] != self.skeleton.pose_dim + 3:
            raise ValueError(
                f"clips must be (N, F, {self.skeleton.pose_dim + 3}) for skeleton {self.skeleton.name}, got {self.clips.shape}"
            )
        if not (len(self.source) == len(self.segment) == len(self.start) == n):
            raise ValueError("source, segment and start must have one entry per clip")
        for name in ("style", "content"):
            labels = getattr(self, name)
            if labels is not None and len(labels) != n:
                raise ValueError(f"{name} must have one entry per clip ({n}), got {len(labels)}")

    @property
    def styles(self) -> tuple[str, ...]:
        """The sorted distinct style labels (empty without style metadata)."""
        return tuple(sorted(set(self.style.tolist()))) if self.style is not None else ()

    @property
    def pose_dim(self) -> int:
        return self.skeleton.pose_dim

    def subset(self, index: np.ndarray) -> "PreparedData":
        """The clips at `index` (e.g. one part of `model.data.clips.split`)."""
        return PreparedData(
            self.clips[index], self.skeleton, self.fps, self.source[index], self.segment[index], self.start[index],
            self.licence,
            None if self.style is None else self.style[index],
            None if self.content is None else self.content[index],
        )


def save_prepared(path: str | Path, data: PreparedData) -> None:
    """Write `data` as the CONTRACTS .npz (loadable with allow_pickle=False)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(
        clips=np.asarray(data.clips, dtype=np.float32),
        skeleton=np.array(json.dumps(data.skeleton.to_dict())),
        fps=np.array(float(data.fps)),
        source=np.asarray(data.source, dtype=str),
        segment=np.asarray(data.segment, dtype=np.int64),
        start=np.asarray(data.start, dtype=np.int64),
    )
    if data.licence:
        arrays["licence"] = np.array(data.licence)
    for name in ("style", "content"):
        if getattr(data, name) is not None:
            arrays[name] = np.asarray(getattr(data, name), dtype=str)
    with open(path, "wb") as f:  # a file object: np.savez would otherwise append ".npz"
        np.savez_compressed(f, **arrays)


def load_prepared(path: str | Path) -> PreparedData:
    """Read a prepared .npz. Raises ValueError naming the file when a key is missing or malformed."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"clips", "skeleton", "fps", "source", "segment", "start"} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not a prepared clip file (missing {sorted(missing)})")
            return PreparedData(
                clips=z["clips"].astype(np.float32),
                skeleton=Skeleton.from_dict(json.loads(str(z["skeleton"]))),
                fps=float(z["fps"]),
                source=z["source"].astype(str),
                segment=z["segment"].astype(np.int64),
                start=z["start"].astype(np.int64),
                licence=str(z["licence"]) if "licence" in z.files else "",
                style=z["style"].astype(str) if "style" in z.files else None,
                content=z["content"].astype(str) if "content" in z.files else None,
            )
    except (OSError, KeyError) as e:
        raise ValueError(f"{path}: cannot read prepared clips ({e})") from None
