"""`modiff prepare SRC... --skeleton NAME --out FILE.npz`: mocap files -> prepared 20 fps clips.

Sources may be files or directories (searched recursively) mixing BVH (`.bvh`, cmu21),
DeepMimic motions (`.txt`/`.json` JSON, humanoid3d) and MoGlow `.npz` clip files (cmu21). Each
take is converted to the MoGlow representation at 20 fps and cut into 4 s clips with 50 %
overlap; clips are not augmented in the file.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from model.data.bvh import UNITS
from model.data.clips import CLIP_SECONDS, OVERLAP, slice_clips
from model.data.dataset import PreparedData, save_prepared
from model.data.deepmimic import DEFAULT_LOOP_SECONDS, HUMANOID3D_CHARACTER, load_character
from model.data.moglow import read_moglow
from model.data.readers import KINDS, file_kind, read_take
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


def prepare(
    sources: list[Path],
    skeleton: Skeleton,
    units: str | float = "auto",
    loop_seconds: float = DEFAULT_LOOP_SECONDS,
    facing_sigma_s: float = FACING_SIGMA_S,
    character_file: str | Path | None = None,
    block_clips: int = DEFAULT_BLOCK_CLIPS,
) -> PreparedData:
    """Convert source files into prepared clips (4 s, 20 fps, 50 % overlap).

    A looped cycle tiled into a take is one segment (its clips repeat one cycle, so splitting it
    would leak). A natural take is cut into blocks of `block_clips` consecutive clips, each its
    own segment; the one clip that would straddle two blocks is dropped, so no two segments share
    a frame and a segment split can hold back parts of every long take (0: one segment per take).

    Raises:
        ValueError (PrepareError, ReaderError, BvhError, DeepMimicError, MoGlowError) naming the
        file that fails.
    """
    length = int(round(CLIP_SECONDS * FPS))
    hop = int(round(length * (1.0 - OVERLAP)))
    character = load_character(character_file) if character_file else HUMANOID3D_CHARACTER
    clips, source, segment, start = [], [], [], []
    next_segment = 0
    for path in sources:
        if file_kind(path) == "moglow":
            c, index, s = read_moglow(path, skeleton, length, hop, units)
            clips.append(c)
            source += [path.name] * len(c)
            segment.append(index + next_segment)
            start.append(s)
            next_segment += int(index.max()) + 1 if len(index) else 0
            log.info("%s: %d MoGlow clips", path.name, len(c))
            continue
        take = read_take(path, skeleton, FPS, units, loop_seconds, character)
        rep = to_representation(take.positions, skeleton, take.fps, facing_sigma_s)
        c, s = slice_clips(rep.poses, rep.controls, length, hop)
        log_fn = log.warning if len(c) == 0 else log.info
        log_fn(
            "%s: %d frames at %g fps (%.1f s) -> %d clips [%s]",
            path.name, take.num_frames, take.fps, take.seconds, len(c), "; ".join(take.notes),
        )
        if len(c) == 0:
            continue  # shorter than one clip: contributes nothing (and takes no segment index)
        looped = any(n.startswith("looped cycle") for n in take.notes)
        if looped or block_clips <= 0 or len(c) <= block_clips:
            seg = np.zeros(len(c), dtype=np.int64)
        else:
            # clip k -> block k // (block_clips + 1); position block_clips of each period is the straddler
            period = block_clips + 1
            keep = (np.arange(len(c)) % period) != block_clips
            c, s = c[keep], s[keep]
            seg = np.flatnonzero(keep) // period
        clips.append(c)
        source += [take.name] * len(c)
        segment.append(seg + next_segment)
        start.append(s)
        next_segment += int(seg.max()) + 1
    if not clips:
        raise PrepareError(f"no clip of {length} frames could be cut from {len(sources)} source file(s)")
    return PreparedData(
        clips=np.concatenate(clips).astype(np.float32),
        skeleton=skeleton,
        fps=FPS,
        source=np.asarray(source, dtype=str),
        segment=np.concatenate(segment).astype(np.int64),
        start=np.concatenate(start).astype(np.int64),
    )


def _units(value: str) -> str | float:
    if value == "auto" or value in UNITS:
        return value
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"units must be auto, {', '.join(UNITS)} or metres per unit, got {value!r}") from None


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
    parser.add_argument("--character", default=None, help="DeepMimic character file (default: built-in humanoid3d)")
    parser.add_argument("--licence", default="", help="licence / terms of the source data, stored in the file as `licence`")


def run(args: argparse.Namespace) -> int:
    """Run `modiff prepare`; returns 0 on success, 2 when an input cannot be prepared."""
    try:
        skeleton = get_skeleton(args.skeleton)
        sources = find_sources(args.sources)
        if not sources:
            raise PrepareError(f"no supported file in {args.sources}")
        data = prepare(sources, skeleton, args.units, args.loop_seconds, args.facing_sigma, args.character, args.block_clips)
        data.licence = args.licence
    except ValueError as e:  # every reader error is a ValueError whose message names the file
        log.error("%s", e)
        return 2
    try:
        save_prepared(args.out, data)
    except OSError as e:
        log.error("%s: cannot write (%s)", args.out, e.strerror or e)
        return 2
    n_seg = len(np.unique(data.segment))
    log.info(
        "wrote %s: %d clips x %d frames (%d values/frame) from %d segments of %d files",
        args.out, len(data.clips), data.clips.shape[1], data.clips.shape[2], n_seg, len(set(data.source.tolist())),
    )
    return 0
