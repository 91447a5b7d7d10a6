"""Training data: the segment split, augmentation, normalization, windows.

Clips come from ``modiff prepare`` (``model.data.dataset.load_prepared``). Splits are made by
segment (``model.data.clips.split``), training clips are mirrored and time-reversed
(``model.data.clips.augment``), the ``Normalization`` is fitted on the augmented training clips, and
windows (CONTRACTS, "Windows") are cut from normalized clips on the fly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.data.clips import augment, split
from model.data.dataset import PreparedData
from model.runtime.normalization import Normalization


@dataclass
class Splits:
    train: np.ndarray  # (N_train * k, F, P + 3) normalized, augmented
    val: np.ndarray  # (N_val, F, P + 3) normalized, not augmented
    normalization: Normalization
    indices: dict  # {"train": [...], "val": [...], "test": [...]} clip indices into the file


def make_splits(data: PreparedData, fractions: tuple[float, float, float], split_seed: int, do_augment: bool) -> Splits:
    """Split by segment, augment the training clips, fit the normalizer on them, normalize all."""
    tr, va, te = split(data.segment, fractions, seed=split_seed)
    train = data.clips[tr]
    if do_augment:
        train = augment(train, data.skeleton)
    norm = Normalization.fit(train, data.skeleton.pose_dim)
    val = data.clips[va] if len(va) else data.clips[tr[:1]]  # a degenerate file: validate on one training clip
    return Splits(
        train=norm.normalize_clips(train), val=norm.normalize_clips(val), normalization=norm,
        indices={"train": tr.tolist(), "val": va.tolist(), "test": te.tolist()},
    )


class Windows:
    """Every training window of a set of clips: (clip, first frame) pairs, cut on demand.

    A window starting at frame i has history poses [i, i+T_h), controls [i, i+T_h+T_p) and
    target poses [i+T_h, i+T_h+T_p) (CONTRACTS, "Windows").
    """

    def __init__(self, clips: np.ndarray, pose_dim: int, history: int, horizon: int):
        N, F, _ = clips.shape
        if F < history + horizon:
            raise ValueError(f"clips of {F} frames are shorter than a window of T_h + T_p = {history + horizon}")
        self.clips = torch.from_numpy(np.ascontiguousarray(clips))  # (N, F, P + 3)
        self.P, self.Th, self.Tp = pose_dim, history, horizon
        per_clip = F - history - horizon + 1
        self.pairs = np.stack(np.meshgrid(np.arange(N), np.arange(per_clip), indexing="ij"), -1).reshape(-1, 2)  # (W, 2)

    def __len__(self) -> int:
        return len(self.pairs)

    def get(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Windows ``idx`` (B,) -> motion (B, T_h, P), control (B, T_h+T_p, 3), y0 (B, T_p, P)."""
        c, i = self.pairs[idx, 0], self.pairs[idx, 1]
        frames = torch.from_numpy(i[:, None] + np.arange(self.Th + self.Tp)[None, :])  # (B, T_h+T_p)
        w = self.clips[torch.from_numpy(c)[:, None], frames]  # (B, T_h+T_p, P+3)
        return w[:, : self.Th, : self.P], w[:, :, self.P :], w[:, self.Th :, : self.P]


def provenance(data: PreparedData, data_file: str, splits: Splits, split_seed: int) -> dict:
    """A checkpoint's ``data`` section: the file, its sources, the training sources and the split."""
    return {
        "file": data_file,
        "sources": sorted(set(data.source.tolist())),
        "train_sources": sorted(set(data.source[splits.indices["train"]].tolist())),
        "split_seed": split_seed,
        "indices": splits.indices,
    }


def hold_future_controls(control: torch.Tensor, history_frames: int, p: float,
                         gen: torch.Generator) -> torch.Tensor:
    """Windows' controls (B, T_h + T_p, C) as a stream without its future controls sees them.

    With probability ``p`` a window keeps k of its T_p future controls (k uniform in 0 .. T_p - 1;
    0 is the service's prefetch, whose step starts before its first frame's control) and every
    later one repeats the last kept (the history's last when k = 0), as ``GenerationJob.window``
    pads a stream's window. The other windows are returned as they are (a new tensor).
    """
    B, L, _ = control.shape
    T_p = L - history_frames
    held = torch.rand(B, generator=gen) < p
    known = torch.randint(0, T_p, (B,), generator=gen)  # future controls kept
    last = history_frames + known - 1  # index of the last control kept
    idx = torch.arange(L).expand(B, L)
    src = torch.where(held[:, None] & (idx > last[:, None]), last[:, None], idx)
    return torch.gather(control, 1, src[..., None].expand_as(control))
