"""The reader output: one contiguous take of world joint positions at the working frame rate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Take:
    """A contiguous motion in world coordinates, before the MoGlow representation.

    name: source file name (no directory), recorded as each clip's `source`.
    positions: (T, J, 3) world joint positions in metres, y up, in the skeleton's joint order.
    fps: frame rate of `positions`.
    notes: human-readable facts about the conversion (units chosen, loop tiling), for logs.
    """

    name: str
    positions: np.ndarray
    fps: float
    notes: list[str] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def seconds(self) -> float:
        return self.num_frames / self.fps
