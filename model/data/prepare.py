"""`modiff prepare SRC... --skeleton NAME --out FILE.npz`: mocap files -> prepared 20 fps clips.

Sources may be files or directories (searched recursively) mixing BVH (`.bvh`, cmu21),
DeepMimic motions (`.txt`/`.json` JSON, humanoid3d) and MoGlow `.npz` clip files (cmu21). Each
take is converted to the MoGlow representation at 20 fps and cut into clips of `--clip-seconds`
(default 4 s) with 50 % overlap (`--tail-clip`: one more clip ending at the take's last frame
when the hops miss it); clips are not augmented in the file.

Labelled takes (the Bandai Namco set, `model.data.readers.take_labels`) record each clip's
`content` and `style` and are one segment per take (never cut into blocks: the split is by take).
A run mixes labelled and unlabelled sources only as an error. The output is written to a
temporary file beside `--out` and renamed, so a failed run leaves no partial file.
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.bvh import UNITS
from model.data.clips import CLIP_SECONDS, OVERLAP, clip_starts, slice_clips
from model.data.dataset import PreparedData, save_prepared
from model.data.deepmimic import DEFAULT_LOOP_SECONDS, HUMANOID3D_CHARACTER, load_character
from model.data.moglow import read_moglow
from model.data.readers import KINDS, TakeLabels, file_kind, read_take, take_labels
from model.data.representation import FACING_SIGMA_S, to_representation
from model.skeleton import SKELETONS, Skeleton, get_skeleton

log = logging.getLogger(__name__)

FPS = 20.0  # CONTRACTS: prepared clips are 20 fps
DEFAULT_BLOCK_CLIPS = 5  # clips per segment of a natural take (5 clips at 50 % overlap = 12 s)


class PrepareError(ValueError):
    """An input that cannot be prepared; the message names the file."""


def find_sources(paths: list[str | Path]) -> list[Path]:
    """The supported files named by `paths` (files, or directories searched recursively), sorted per argument.

    A file named explicitly must have a supported extension; inside directories, other files
    (README, licences) and .txt files that are not JSON are skipped.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            for f in sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in KINDS):
                if KINDS[f.suffix.lower()] == "deepmimic" and not _looks_like_json(f):
                    log.debug("skipping %s (not JSON)", f)
                    continue
                found.append(f)
        elif p.is_file():
            file_kind(p)  # ReaderError for an unsupported type
            found.append(p)
        else:
            raise PrepareError(f"{p}: no such file or directory")
    return found


def _looks_like_json(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(256).lstrip()[:1] == b"{"


@dataclass
class _Parts:
    """The clips gathered so far, in source order (lists of per-source arrays)."""

    clips: list
    source: list
    segment: list
    start: list
    labels: list  # TakeLabels per clip (labelled sources only)
    next_segment: int = 0

    def add(self, clips: np.ndarray, name: str, seg: np.ndarray, start: np.ndarray, labels: TakeLabels | None) -> None:
        """Append one source's clips (M, F, P + 3), its local segment numbers (M,) and starts (M,)."""
        self.clips.append(clips)
        self.source += [name] * len(clips)
        self.segment.append(seg + self.next_segment)
        self.start.append(start)
        if labels is not None:
            self.labels += [labels] * len(clips)
        self.next_segment += int(seg.max()) + 1 if len(seg) else 0


def source_labels(sources: list[Path]) -> list[TakeLabels | None]:
    """Labels of every source (`take_labels`), all present or all absent.

    Raises:
        ReaderError for a Bandai name that does not parse; PrepareError when some sources have
        labels and others do not (naming one of each).
    """
    labels = [take_labels(p) for p in sources]
    have = [p for p, lab in zip(sources, labels) if lab is not None]
    lack = [p for p, lab in zip(sources, labels) if lab is None]
    if have and lack:
        raise PrepareError(
            f"{len(have)} source(s) have content/style labels (e.g. {have[0]}) but {len(lack)} do not "
            f"(e.g. {lack[0]}): prepare labelled (Bandai) takes in a file of their own"
        )
    return labels


def block_segments(n_clips: int, block_clips: int, tail: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(kept clip positions (M,), segment of each (M,)) of a natural take cut into blocks.

    Clip k goes to block k // (block_clips + 1); position block_clips of each period straddles
    two blocks and is dropped. block_clips <= 0 or a take of at most block_clips clips: one segment.
    `tail`: the last of the `n_clips` is a tail clip (`clip_starts(..., tail=True)`); it overlaps
    only the last regular clip and the one before, so it joins the last kept clip's segment.
    """
    regular = n_clips - int(tail)
    if block_clips <= 0 or regular <= block_clips:
        return np.arange(n_clips), np.zeros(n_clips, dtype=np.int64)
    period = block_clips + 1
    keep = np.flatnonzero((np.arange(regular) % period) != block_clips)
    seg = keep // period
    if tail:
        keep, seg = np.append(keep, regular), np.append(seg, seg[-1])
    return keep, seg


def prepare(
    sources: list[Path],
    skeleton: Skeleton,
    units: str | float = "auto",
    loop_seconds: float = DEFAULT_LOOP_SECONDS,
    facing_sigma_s: float = FACING_SIGMA_S,
    character_file: str | Path | None = None,
    block_clips: int = DEFAULT_BLOCK_CLIPS,
    clip_seconds: float = CLIP_SECONDS,
    tail_clip: bool = False,
) -> PreparedData:
    """Convert source files into prepared clips (`clip_seconds`, 20 fps, 50 % overlap).

    A looped cycle tiled into a take is one segment (its clips repeat one cycle, so splitting it
    would leak). A labelled (Bandai) take is one segment. Any other natural take is cut into
    blocks of `block_clips` consecutive clips, each its own segment; the one clip that would
    straddle two blocks is dropped, so no two segments share a frame and a segment split can
    hold back parts of every long take (0: one segment per take). `tail_clip` adds a clip ending
    at each take's last frame when the hops miss it (MoGlow .npz clip files are cut as they are).

    Raises:
        ValueError (PrepareError, ReaderError, BvhError, DeepMimicError, MoGlowError) naming the
        file that fails.
    """
    length = int(round(clip_seconds * FPS))
    if length < 2:
        raise PrepareError(f"clip length {clip_seconds:g} s is under 2 frames at {FPS:g} fps")
    hop = max(1, int(round(length * (1.0 - OVERLAP))))
    labels = source_labels(sources)
    character = load_character(character_file) if character_file else HUMANOID3D_CHARACTER
    parts = _Parts([], [], [], [], [])
    for path, lab in zip(sources, labels):
        if file_kind(path) == "moglow":
            c, index, s = read_moglow(path, skeleton, length, hop, units)
            parts.add(c, path.name, index, s, None)
            log.info("%s: %d MoGlow clips", path.name, len(c))
            continue
        take = read_take(path, skeleton, FPS, units, loop_seconds, character)
        rep = to_representation(take.positions, skeleton, take.fps, facing_sigma_s)
        c, s = slice_clips(rep.poses, rep.controls, length, hop, tail_clip)
        log_fn = log.warning if len(c) == 0 else log.info
        log_fn(
            "%s: %d frames at %g fps (%.1f s) -> %d clips%s [%s]",
            path.name, take.num_frames, take.fps, take.seconds, len(c),
            f" ({lab.content}, {lab.style})" if lab else "", "; ".join(take.notes),
        )
        if len(c) == 0:
            continue  # shorter than one clip: contributes nothing (and takes no segment index)
        looped = any(n.startswith("looped cycle") for n in take.notes)
        has_tail = len(c) > len(clip_starts(take.num_frames, length, hop))
        keep, seg = block_segments(len(c), 0 if (looped or lab is not None) else block_clips, has_tail)
        parts.add(c[keep], take.name, seg, s[keep], lab)
    if not parts.clips:
        raise PrepareError(f"no clip of {length} frames could be cut from {len(sources)} source file(s)")
    labelled = bool(parts.labels)
    return PreparedData(
        clips=np.concatenate(parts.clips).astype(np.float32),
        skeleton=skeleton,
        fps=FPS,
        source=np.asarray(parts.source, dtype=str),
        segment=np.concatenate(parts.segment).astype(np.int64),
        start=np.concatenate(parts.start).astype(np.int64),
        style=np.asarray([lab.style for lab in parts.labels], dtype=str) if labelled else None,
        content=np.asarray([lab.content for lab in parts.labels], dtype=str) if labelled else None,
    )


def write_atomically(path: str | Path, data: PreparedData) -> None:
    """`save_prepared` to a temporary file in `path`'s directory, then rename it onto `path`.

    A failure (or an interrupt) removes the temporary file and leaves `path` as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a unique name opened like any file (mkstemp's 0600 mode would survive the rename)
    tmp = path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    try:
        save_prepared(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _units(value: str) -> str | float:
    if value == "auto" or value in UNITS:
        return value
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"units must be auto, {', '.join(UNITS)} or metres per unit, got {value!r}") from None


def _clip_seconds(value: str) -> float:
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not np.isfinite(seconds) or seconds * FPS < 2:
        raise argparse.ArgumentTypeError(f"clip seconds must be a number of at least {2 / FPS:g}, got {value!r}")
    return seconds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `modiff prepare`."""
    parser.add_argument("sources", nargs="+", metavar="SRC", help="BVH / DeepMimic / MoGlow .npz files or directories")
    parser.add_argument("--skeleton", required=True, choices=sorted(SKELETONS), help="skeleton of the output clips")
    parser.add_argument("--out", required=True, help="output .npz (CONTRACTS prepared data file)")
    parser.add_argument(
        "--units", type=_units, default="auto",
        help="BVH / MoGlow .npz length unit: auto (a prepared file's skeleton, else from the leg length), "
        "cmu (x0.056444, the published MoGlow data), cm, m, mm, inch, or metres per unit",
    )
    parser.add_argument(
        "--loop-seconds", type=float, default=DEFAULT_LOOP_SECONDS,
        help=f"tile looped DeepMimic cycles to at least this long (default {DEFAULT_LOOP_SECONDS:g} s; 0: no tiling)",
    )
    parser.add_argument(
        "--facing-sigma", type=float, default=FACING_SIGMA_S,
        help=f"Gaussian smoothing of the facing direction, seconds (default {FACING_SIGMA_S:.3f})",
    )
    parser.add_argument(
        "--block-clips", type=int, default=DEFAULT_BLOCK_CLIPS,
        help=f"cut natural takes into segments of this many clips, dropping the straddling clip "
        f"(default {DEFAULT_BLOCK_CLIPS}; 0: one segment per take)",
    )
    parser.add_argument(
        "--clip-seconds", type=_clip_seconds, default=CLIP_SECONDS,
        help=f"clip length in seconds at {FPS:g} fps, 50 %% overlap (default {CLIP_SECONDS:g}; "
        "training needs at least T_h + T_p frames)",
    )
    parser.add_argument(
        "--tail-clip", action="store_true",
        help="add a clip ending at each take's last frame when the regular hops miss the end",
    )
    parser.add_argument("--character", default=None, help="DeepMimic character file (default: built-in humanoid3d)")
    parser.add_argument("--licence", default="", help="licence / terms of the source data, stored in the file as `licence`")


def run(args: argparse.Namespace) -> int:
    """Run `modiff prepare`; returns 0 on success, 2 when an input cannot be prepared."""
    try:
        skeleton = get_skeleton(args.skeleton)
        sources = find_sources(args.sources)
        if not sources:
            raise PrepareError(f"no supported file in {args.sources}")
        data = prepare(
            sources, skeleton, args.units, args.loop_seconds, args.facing_sigma, args.character, args.block_clips,
            args.clip_seconds, args.tail_clip,
        )
        data.licence = args.licence
    except ValueError as e:  # every reader error is a ValueError whose message names the file
        log.error("%s", e)
        return 2
    try:
        write_atomically(args.out, data)
    except OSError as e:
        log.error("%s: cannot write (%s)", args.out, e.strerror or e)
        return 2
    n_seg = len(np.unique(data.segment))
    log.info(
        "wrote %s: %d clips x %d frames (%d values/frame) from %d segments of %d files%s",
        args.out, len(data.clips), data.clips.shape[1], data.clips.shape[2], n_seg, len(set(data.source.tolist())),
        "" if data.style is None else f", labelled ({len(set(data.style.tolist()))} styles, "
        f"{len(set(data.content.tolist()))} contents)",
    )
    return 0
