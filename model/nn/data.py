"""Training data: the take split, augmentation, normalization, windows, style labels.

Clips come from ``modiff prepare`` (``model.data.dataset.load_prepared``). Splits are made by
take (``split_clips``: ``model.data.clips.split_data``, stratified by content and style for
labelled data), training clips are mirrored and time-reversed (``model.data.clips.augment``), the
``Normalization`` is fitted on the augmented training clips, and windows (CONTRACTS, "Windows")
are cut from normalized clips on the fly. Labelled data (``PreparedData.style``) gives each clip
the one-hot of its style (a clip's style is constant; its mirrored and reversed copies keep it),
and each window the per-frame weights of its T_h + T_p frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.data import clips as data_clips
from model.data.clips import augment
from model.data.dataset import PreparedData
from model.runtime.normalization import Normalization


def split_clips(data: PreparedData, fractions: tuple[float, float, float], seed: int):
    """The training's (train, val, test) clip indices: ``model.data.clips.split_data`` (whole takes,
    stratified by content and style when the data is labelled), or, where that function does not
    exist yet, ``model.data.clips.split`` by segment. ``model.eval.protocol.split_parts`` makes the
    same call, so evaluation finds the same test takes."""
    split_data = getattr(data_clips, "split_data", None)
    if split_data is None:
        return data_clips.split(data.segment, fractions, seed=seed)
    return split_data(data, fractions, seed)


def style_one_hot(data: PreparedData, styles: tuple[str, ...]) -> np.ndarray | None:
    """(N, K) float32 one-hot of each clip's style in ``styles`` order; None for unlabelled data."""
    if data.style is None:
        return None
    labels = np.asarray(data.style).astype(str)
    unknown = sorted(set(labels.tolist()) - set(styles))
    if unknown:
        raise ValueError(f"style labels {unknown} are not among the model's styles {list(styles)}")
    index = {name: k for k, name in enumerate(styles)}
    out = np.zeros((len(labels), len(styles)), np.float32)
    out[np.arange(len(labels)), [index[n] for n in labels]] = 1.0
    return out


@dataclass
class Splits:
    train: np.ndarray  # (N_train * k, F, P + 3) normalized, augmented
    val: np.ndarray  # (N_val, F, P + 3) normalized, not augmented
    normalization: Normalization
    indices: dict  # {"train": [...], "val": [...], "test": [...]} clip indices into the file
    train_style: np.ndarray | None = None  # (N_train * k, K) one-hot per training clip, aligned with train
    val_style: np.ndarray | None = None  # (N_val, K) one-hot per validation clip


def make_splits(data: PreparedData, fractions: tuple[float, float, float], split_seed: int, do_augment: bool,
                styles: tuple[str, ...] = ()) -> Splits:
    """Split by take, augment the training clips, fit the normalizer on them, normalize all.

    ``styles``: the model's style names (one-hot order); with labelled data each clip, and each
    of its augmented copies, gets the one-hot of its style.
    """
    tr, va, te = split_clips(data, fractions, split_seed)
    train = data.clips[tr]
    if do_augment:
        train = augment(train, data.skeleton)
    norm = Normalization.fit(train, data.skeleton.pose_dim)
    va_clips = va if len(va) else tr[:1]  # a degenerate file: validate on one training clip
    one_hot = style_one_hot(data, styles) if styles else None
    train_style = val_style = None
    if one_hot is not None:
        # augment stacks k whole copies of the clips in order (originals, mirrored, reversed,
        # mirrored + reversed): copy c of clip i is row c * N + i, and keeps clip i's style
        train_style = np.tile(one_hot[tr], (len(train) // max(1, len(tr)), 1))
        val_style = one_hot[va_clips]
    return Splits(
        train=norm.normalize_clips(train), val=norm.normalize_clips(data.clips[va_clips]), normalization=norm,
        indices={"train": tr.tolist(), "val": va.tolist(), "test": te.tolist()},
        train_style=train_style, val_style=val_style,
    )


class Windows:
    """Every training window of a set of clips: (clip, first frame) pairs, cut on demand.

    A window starting at frame i has history poses [i, i+T_h), controls [i, i+T_h+T_p) and
    target poses [i+T_h, i+T_h+T_p) (CONTRACTS, "Windows").
    """

    def __init__(self, clips: np.ndarray, pose_dim: int, history: int, horizon: int,
                 styles: np.ndarray | None = None):
        N, F, _ = clips.shape
        if F < history + horizon:
            raise ValueError(f"clips of {F} frames are shorter than a window of T_h + T_p = {history + horizon}")
        if styles is not None and len(styles) != N:
            raise ValueError(f"styles: expected one row per clip ({N}), got {len(styles)}")
        self.clips = torch.from_numpy(np.ascontiguousarray(clips))  # (N, F, P + 3)
        self.styles = None if styles is None else torch.from_numpy(np.asarray(styles, np.float32))  # (N, K)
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

    def style(self, idx: np.ndarray) -> torch.Tensor | None:
        """Style weights of windows ``idx`` (B,): (B, T_h+T_p, K), the clip's one-hot on every frame
        (None for unlabelled clips)."""
        if self.styles is None:
            return None
        rows = self.styles[torch.from_numpy(np.asarray(self.pairs[idx, 0]))]  # (B, K)
        return rows[:, None, :].expand(-1, self.Th + self.Tp, -1).contiguous()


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
