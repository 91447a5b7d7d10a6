"""One entry point for the motion readers: a source file in, a Take (world positions at 20 fps) out.

`take_labels` reads the content and style of a Bandai Namco Research Motiondataset take from its
file name (`dataset-2_{content}_{style}_{id}.bvh`); every other file has no labels.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from model.data.bvh import BvhError, read_bvh
from model.data.deepmimic import DEFAULT_LOOP_SECONDS, HUMANOID3D_CHARACTER, Character, read_deepmimic
from model.data.motion import Take
from model.skeleton import Skeleton

# file extension -> reader kind; MoGlow .npz files hold finished clips, not takes
KINDS = {".bvh": "bvh", ".txt": "deepmimic", ".json": "deepmimic", ".npz": "moglow"}
# the skeleton each kind of take file yields (None: any skeleton whose joints the file names;
# BVH files are CMU takes (cmu21) or modiff's own exports, which name the exported skeleton's joints)
KIND_SKELETON = {"bvh": None, "deepmimic": "humanoid3d"}
CMU_BVH_SKELETON = "cmu21"

# Bandai Namco Research Motiondataset 2: a file whose name starts with BANDAI_PREFIX is one of its
# takes and must name a known content and style (the locomotion contents; not the hand gestures)
BANDAI_PREFIX = "dataset-2_"
BANDAI_CONTENTS = ("walk", "walk-turn-left", "walk-turn-right", "run")
BANDAI_STYLES = ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful")
_BANDAI_NAME = re.compile(r"dataset-2_(?P<content>[a-z-]+)_(?P<style>[a-z]+)_(?P<id>[0-9]+)\.bvh")


class ReaderError(ValueError):
    """A file no reader can turn into a take of the requested skeleton; the message names it."""


@dataclass(frozen=True)
class TakeLabels:
    """What a take shows: its content (e.g. "walk-turn-left") and style (e.g. "elderly")."""

    content: str
    style: str


def take_labels(path: str | Path) -> TakeLabels | None:
    """Content and style of a Bandai take from its file name; None for a file of no labelled set.

    Raises:
        ReaderError naming the file when its name starts with BANDAI_PREFIX but is not
        `dataset-2_{content}_{style}_{id}.bvh` with a content of BANDAI_CONTENTS and a style of
        BANDAI_STYLES.
    """
    name = Path(path).name
    if not name.startswith(BANDAI_PREFIX):
        return None
    m = _BANDAI_NAME.fullmatch(name)
    if m is None:
        raise ReaderError(
            f"{path}: a Bandai take name must be {BANDAI_PREFIX}{{content}}_{{style}}_{{id}}.bvh, got {name!r}"
        )
    content, style = m["content"], m["style"]
    if content not in BANDAI_CONTENTS:
        raise ReaderError(f"{path}: unknown Bandai content {content!r} (expected one of {', '.join(BANDAI_CONTENTS)})")
    if style not in BANDAI_STYLES:
        raise ReaderError(f"{path}: unknown Bandai style {style!r} (expected one of {', '.join(BANDAI_STYLES)})")
    return TakeLabels(content, style)


def file_kind(path: str | Path) -> str:
    """'bvh', 'deepmimic' or 'moglow' from the extension; ReaderError for anything else."""
    path = Path(path)
    try:
        return KINDS[path.suffix.lower()]
    except KeyError:
        raise ReaderError(f"{path}: unsupported file type {path.suffix!r} (expected {', '.join(sorted(KINDS))})") from None


def read_take(
    path: str | Path,
    skeleton: Skeleton,
    fps: float = 20.0,
    units: str | float = "auto",
    loop_seconds: float = DEFAULT_LOOP_SECONDS,
    character: Character = HUMANOID3D_CHARACTER,
) -> Take:
    """Read a BVH (cmu21, or any skeleton it names) or DeepMimic (humanoid3d) file as a Take at `fps`.

    Args:
        units: BVH length unit (see model.data.bvh). loop_seconds: tiling of looped DeepMimic cycles.
        character: DeepMimic character (joint offsets).
    Raises:
        ReaderError when the file type does not give `skeleton` (or is a MoGlow clip file), and the
        readers' BvhError / DeepMimicError (all ValueError, naming the file) when reading fails
        (a BVH file without the skeleton's joints names the first one missing).
    """
    kind = file_kind(path)
    if kind not in KIND_SKELETON:
        raise ReaderError(f"{path}: a MoGlow .npz holds prepared clips, not a take (use model.data.moglow.read_moglow)")
    wanted = KIND_SKELETON[kind]
    if wanted is not None and wanted != skeleton.name:
        raise ReaderError(f"{path}: a {kind} file gives {wanted} joints, not {skeleton.name} (use --skeleton {wanted})")
    if kind == "bvh":
        try:
            return read_bvh(path, skeleton, fps, units)
        except BvhError as e:
            if skeleton.name == CMU_BVH_SKELETON:
                raise
            raise BvhError(f"{e} (a CMU BVH file gives {CMU_BVH_SKELETON} joints: use --skeleton {CMU_BVH_SKELETON})") from None
    return read_deepmimic(path, fps, character, loop_seconds)
