"""``modiff generate`` and ``modiff reconstruct``: the runtime without the service (torch-free).

Clip files are prepared data files (docs/CONTRACTS.md): ``FILE.npz[:clip]`` picks clip ``clip``
(default 0) of ``clips`` (N, 80, 3J + 3), poses then controls.

Named controls (``--controls``): comma-separated segments ``NAME[:FRAMES]`` of the commands of
``model.runtime.commands`` (walk, run, stop, turn-left, turn-right, strafe-left, strafe-right,
backward, spin-left, spin-right); segments without FRAMES share the frames of ``--frames`` that
the others leave (``walk,turn-left:20`` with ``--frames 100``: 80 frames of walking, then 20 of
turning), and the last command is held if the segments are shorter. The controls ramp from the
history's last control (``command_controls``); ``--speed`` (m/s) and ``--turn-rate`` (rad/s) set
the speed and turn rate of every segment that takes them, instead of the calibrated defaults
(the manifest's ``commands`` speeds of the style in effect, else ``commands.DEFAULT_SPEEDS``).

Styles (a bundle trained with style labels, its manifest's ``style`` section): ``--style NAME``
is the style from the first frame (default: the manifest's ``style.default``), ``--style-change
FRAME:NAME`` (repeatable) ramps to NAME from generated frame FRAME on over the manifest's
``style.ramp_frames`` (``model.runtime.style``). An unknown name, or a style for a bundle without
styles, exits with a message listing the bundle's styles.

Missing parts (``--missing``, comma-separated, repeatable): ``right-arm``, ``left-arm``,
``right-leg``, ``left-leg`` (the shoulder or hip joint and every joint below it),
``joints:NAME+NAME`` (names or indices), each optionally limited to frames ``@A-B``;
``frames:A-B`` drops whole frames. Frame ranges are 0-based and inclusive.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from model.runtime.reconstruction import RECONSTRUCTION_METHODS
from model.runtime.samplers import SAMPLER_NAMES, SamplerSpec

COMMAND_TAKES_NAME = True
log = logging.getLogger(__name__)



def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    """Options of ``modiff generate`` or ``modiff reconstruct`` (``name``)."""
    parser.add_argument("--bundle", default=None,
                        help="bundle directory or shipped bundle name (default, default-int8; default: the shipped default)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--sampler", default=None, metavar="NAME[:STEPS]",
                        help=f"sampler, NAME one of {', '.join(SAMPLER_NAMES)}, e.g. ddim:4 (default: the bundle's)")
    parser.add_argument("--steps", type=int, default=None,
                        help="network calls per frame, 1..S, when --sampler names none (default: the bundle's; "
                             "with --sampler NAME alone, S for ddpm)")
    parser.add_argument("--frames-per-step", type=int, default=None, help="frames kept per denoising loop (1..T_p)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    parser.add_argument("--out", type=Path, required=True,
                        help="output .npz, or .bvh for a BVH take (centimetres, y up; see docs/SERVICE.md)")
    if name == "generate":
        parser.add_argument("--history", required=True, help="FILE.npz[:clip]: the history is the clip's first T_h frames")
        parser.add_argument("--history-start", type=int, default=0, help="first history frame inside the clip")
        parser.add_argument("--controls", required=True,
                            help="FILE.npz[:clip] (its frames after the history) or named segments, e.g. walk:40,turn-left")
        parser.add_argument("--frames", type=int, default=None,
                            help="frames to generate (default: all the file's controls, or 100 for named controls)")
        parser.add_argument("--speed", type=float, default=None,
                            help="speed in m/s of the named controls that take one (default: calibrated per command)")
        parser.add_argument("--turn-rate", type=float, default=None,
                            help="turn rate in rad/s of the named controls that take one (default: calibrated)")
        parser.add_argument("--style", default=None,
                            help="style from the first frame, for a bundle with styles (default: its manifest's)")
        parser.add_argument("--style-change", action="append", default=None, metavar="FRAME:NAME",
                            help="ramp to style NAME from generated frame FRAME on (repeatable), e.g. 40:exhausted")
    elif name == "reconstruct":
        parser.add_argument("--input", required=True, help="FILE.npz[:clip]: the motion to damage and reconstruct")
        parser.add_argument("--missing", action="append", required=True,
                            help="right-arm, left-leg, joints:NAME+NAME, each with optional @A-B; frames:A-B")
        parser.add_argument("--method", choices=RECONSTRUCTION_METHODS, default="paper",
                            help="paper (Sec. III-E, default), inpaint (masked diffusion) or naive (interpolation)")
    else:
        raise ValueError(f"model.runtime.cli: unknown command {name!r}")


# ----- inputs ---------------------------------------------------------------------------------
def parse_clip_arg(text: str) -> tuple[Path, int]:
    """``FILE.npz[:clip]`` -> (path, clip index)."""
    path, sep, idx = text.rpartition(":")
    if sep and path.endswith(".npz") and idx.isdigit():
        return Path(path), int(idx)
    return Path(text), 0


def load_clip(text: str, pose_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses (80, P) and controls (80, 3) of one clip of a prepared file."""
    path, idx = parse_clip_arg(text)
    if not path.is_file():
        raise SystemExit(f"{path.name}: file not found")
    with np.load(path, allow_pickle=False) as z:
        if "clips" not in z.files:
            raise SystemExit(f"{path.name}: not a prepared clip file (no 'clips' array)")
        clips = z["clips"]
        name = json.loads(str(z["skeleton"]))["name"] if "skeleton" in z.files else "?"
    if not 0 <= idx < clips.shape[0]:
        raise SystemExit(f"{path.name}: clip {idx} out of range (file has {clips.shape[0]})")
    if clips.shape[-1] != pose_dim + 3:
        raise SystemExit(f"{path.name}: clips have {clips.shape[-1] - 3} pose values (skeleton {name}), "
                         f"the bundle expects {pose_dim}")
    clip = clips[idx].astype(np.float32)
    bad = np.argwhere(~np.isfinite(clip))
    if len(bad):
        raise SystemExit(f"{path.name}: clip {idx} frame {bad[0][0]} has a value that is not a finite float32 number")
    return clip[:, :pose_dim], clip[:, pose_dim:]


def named_controls(spec: str, frames: int, manifest, start=None, speed: float | None = None,
                   turn_rate: float | None = None, style: str | None = None,
                   style_changes=()) -> np.ndarray:
    """Controls (frames, 3) from ``NAME[:FRAMES],...`` (see the module docstring), ramped from ``start``,
    at the manifest's command speeds (``Manifest.command_speeds``) of the style in effect: ``style``
    (None: the manifest's default style) from the first frame, then each of ``style_changes``
    ((frame, name), sorted by frame) from its frame on."""
    from model.runtime.commands import COMMAND_NAMES, DEFAULT_TABLE, Command, command_controls, takes

    segs = []
    for seg in [s.strip() for s in spec.split(",") if s.strip()]:
        name, _, count = seg.partition(":")
        if name not in COMMAND_NAMES:
            raise SystemExit(f"--controls: unknown control {name!r} (expected one of {', '.join(COMMAND_NAMES)})")
        if count and not count.isdigit():
            raise SystemExit(f"--controls: {seg!r}: expected NAME or NAME:FRAMES")
        segs.append([name, int(count) if count else None])
    # Segments without a length share the frames the others leave (the first ones take the rest).
    open_ = [i for i, (_, n) in enumerate(segs) if n is None]
    left = max(frames - sum(n for _, n in segs if n is not None), 0)
    for k, i in enumerate(open_):
        segs[i][1] = left // len(open_) + (k < left % len(open_))
    segs = [seg for seg in segs if seg[1] > 0]
    total = sum(n for _, n in segs)
    if not segs:
        raise SystemExit("--controls: no frames")
    if total < frames:
        segs[-1][1] += frames - total  # the last command is held
    commands = []
    for name, n in segs:
        commands.append(Command(name, n, speed if "speed" in takes(name) else None,
                                turn_rate if "turn_rate" in takes(name) else None))
    spec_style = getattr(manifest, "style", None)
    initial = style if style is not None else (spec_style.default if spec_style is not None else None)
    table = getattr(manifest, "command_speeds", DEFAULT_TABLE)
    try:
        out = command_controls(_with_style_changes(commands, style_changes), manifest.fps, manifest.dr_positive,
                               start=start, speeds=table, field="--controls", style=initial)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    return out[:frames]


def _with_style_changes(commands: list, changes) -> list:
    """``commands`` cut at the frames of ``changes`` ((frame, name), sorted by frame), each piece from
    a change on naming its style (several at one frame: the last)."""
    from dataclasses import replace

    out, at, k = [], 0, 0
    for c in commands:
        end, pos, style = at + c.frames, at, c.style
        while k < len(changes) and changes[k][0] < end:
            f, name = changes[k]
            k += 1
            if f > pos:
                out.append(replace(c, frames=f - pos, style=style))
                pos = f
            style = name
        out.append(replace(c, frames=end - pos, style=style))
        at = end
    return out


def _frame_range(text: str, F: int) -> np.ndarray:
    a, _, b = text.partition("-")
    lo, hi = int(a), int(b) if b else int(a)
    if not (0 <= lo <= hi < F):
        raise SystemExit(f"--missing: frame range {text} outside 0-{F - 1}")
    return np.arange(lo, hi + 1)


def limb_joints(skeleton, root: int) -> list[int]:
    """``root`` and every joint below it."""
    joints = [root]
    for j, parent in enumerate(skeleton.parents):
        if parent in joints and j not in joints:
            joints.append(j)
    return joints


def missing_mask(specs: list[str], skeleton, F: int) -> np.ndarray:
    """(F, J) bool mask of the joints to remove, from ``--missing`` specs."""
    J = skeleton.num_joints
    mask = np.zeros((F, J), bool)
    limbs = {"right-arm": skeleton.shoulders[1], "left-arm": skeleton.shoulders[0],
             "right-leg": skeleton.hips[1], "left-leg": skeleton.hips[0]}
    for spec in [s.strip() for arg in specs for s in arg.split(",") if s.strip()]:
        if spec.startswith("frames:"):
            mask[_frame_range(spec[len("frames:"):], F)] = True
            continue
        what, _, rng = spec.partition("@")
        frames = _frame_range(rng, F) if rng else np.arange(F)
        if what in limbs:
            joints = limb_joints(skeleton, limbs[what])
        elif what.startswith("joints:"):
            joints = []
            for tok in what[len("joints:"):].split("+"):
                if tok.isdigit() and int(tok) < J:
                    joints.append(int(tok))
                elif tok in skeleton.joints:
                    joints.append(skeleton.joints.index(tok))
                else:
                    raise SystemExit(f"--missing: unknown joint {tok!r} (skeleton {skeleton.name})")
        else:
            raise SystemExit(f"--missing: cannot read {spec!r} (expected right-arm, left-arm, right-leg, "
                             "left-leg, joints:NAME+NAME, optionally @A-B, or frames:A-B)")
        mask[np.ix_(frames, joints)] = True
    return mask


def sampler_from_args(args, manifest):
    """The sampler the flags ask for (``--sampler`` read by ``SamplerSpec.parse``), checked against
    the bundle (the CLI is the runtime's boundary)."""
    k = args.frames_per_step
    if k is not None and not 1 <= k <= manifest.horizon_frames:
        raise SystemExit(f"--frames-per-step: expected 1..{manifest.horizon_frames} (the model's horizon), got {k}")

    default = manifest.default_sampler
    if args.sampler is None and args.steps is None:
        return default
    try:
        asked = SamplerSpec.parse(args.sampler, default_steps=0, field="--sampler") if args.sampler else None
    except ValueError as e:
        raise SystemExit(str(e)) from None
    name = asked.name if asked is not None else default.name
    if asked is not None and asked.steps:  # NAME:STEPS
        if args.steps is not None:
            raise SystemExit(f"--steps: --sampler {args.sampler} gives the steps already")
        steps = asked.steps
    elif args.steps is not None:
        steps = args.steps
    elif name == default.name:
        steps = default.steps
    else:
        steps = manifest.schedule.steps
    spec = SamplerSpec(name=name, steps=int(steps))
    try:
        spec.validate(manifest.schedule)
    except ValueError as e:
        raise SystemExit(f"--steps: {e}") from None
    return spec


def style_from_args(args, manifest, frames: int) -> tuple[str | None, list[tuple[int, str]]]:
    """``--style`` and ``--style-change`` checked against the bundle: (style, [(frame, name), ...]
    sorted by frame)."""
    from model.runtime.style import StyleError, no_styles_error

    changes = []
    for text in args.style_change or []:
        frame, sep, name = text.partition(":")
        if not sep or not frame.strip().isdigit() or not name.strip():
            raise SystemExit(f"--style-change: {text!r}: expected FRAME:NAME, e.g. 40:exhausted")
        if int(frame) >= frames:
            raise SystemExit(f"--style-change: {text!r}: frame {int(frame)} is not generated (--frames {frames})")
        changes.append((int(frame), name.strip()))
    names = ([] if args.style is None else [("--style", args.style)]) + [("--style-change", n) for _, n in changes]
    for flag, name in names:
        try:
            if manifest.style is None:
                raise no_styles_error(name)
            manifest.style.one_hot(name)
        except StyleError as e:
            raise SystemExit(f"{flag}: {e}") from None
    return args.style, sorted(changes, key=lambda c: c[0])


def _write(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    log.info("wrote %s", path)


def _write_bvh(path: Path, manifest, poses: np.ndarray, trajectory: np.ndarray, observed: np.ndarray) -> None:
    """A BVH take of local poses on their trajectory; bone offsets measured on the ``observed`` (N, J) values."""
    from model.runtime.bvh_writer import export_bvh

    ex = export_bvh(manifest.skeleton, manifest.fps, poses, trajectory, observed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(ex.text)
    err = ex.position_error() * manifest.skeleton.unit_cm
    log.info("wrote %s: %d frames; joint position error of the rigid skeleton: mean %.2f cm, max %.2f cm",
             path, len(poses), float(err.mean()), float(err.max()))


def _is_bvh(path: Path) -> bool:
    return path.suffix.lower() == ".bvh"


# ----- commands -------------------------------------------------------------------------------
def _generate(args, bundle) -> int:
    from model.runtime.synthesis import generate
    from model.runtime.trajectory import history_trajectory, to_world

    m = bundle.manifest
    T_h = m.history_frames
    poses, ctl = load_clip(args.history, m.pose_dim)
    s0 = args.history_start
    if not 0 <= s0 <= poses.shape[0] - T_h:
        raise SystemExit(f"--history-start: expected 0..{poses.shape[0] - T_h}, got {s0}")
    hist_p, hist_c = poses[s0:s0 + T_h], ctl[s0:s0 + T_h]
    named = parse_clip_arg(args.controls)[0].suffix != ".npz"
    if named:
        frames = args.frames or 100
        if frames < 1:
            raise SystemExit("--frames: expected >= 1")
        style, changes = style_from_args(args, m, frames)
        controls = named_controls(args.controls, frames, m, start=hist_c[-1], speed=args.speed, turn_rate=args.turn_rate,
                                  style=style, style_changes=changes)
    else:
        _, fctl = load_clip(args.controls, m.pose_dim)
        same = parse_clip_arg(args.controls) == parse_clip_arg(args.history)
        controls = fctl[s0 + T_h:] if same else fctl
        frames = args.frames or controls.shape[0]
        if controls.shape[0] == 0:
            raise SystemExit("--controls: the clip has no frames after the history")
    if frames < 1:
        raise SystemExit("--frames: expected >= 1")
    sampler = sampler_from_args(args, m)
    if not named:
        style, changes = style_from_args(args, m, frames)
    res = generate(bundle, hist_p, hist_c, controls[:frames], seed=args.seed, sampler=sampler,
                   frames_per_step=args.frames_per_step, frames=frames, style=style, style_changes=changes)
    controls = controls[:frames]
    if controls.shape[0] < frames:
        controls = np.concatenate([controls, np.repeat(controls[-1:], frames - controls.shape[0], axis=0)])
    log.info("generated %d frames (%s, %d steps, %d frames per step, seed %d)", frames, res.sampler.name,
             res.sampler.steps, res.frames_per_step, args.seed)
    if _is_bvh(args.out):  # the history, then the generated frames, on one world path
        poses = np.concatenate([hist_p, res.frames])
        observed = np.zeros((len(poses), m.skeleton.num_joints), bool)
        observed[:T_h] = True
        _write_bvh(args.out, m, poses, np.concatenate([history_trajectory(hist_c), res.trajectory]), observed)
        return 0
    styled = {}
    if m.style is not None:  # the weights each generated frame was conditioned on, and their names
        from model.runtime.style import StyleTrack

        track = StyleTrack(m.style, style)
        for frame, name in changes:
            track.set_style(name, frame)
        styled = {"style_weights": track.weights(np.arange(frames)), "style_names": json.dumps(list(m.style.names))}
    _write(args.out, frames=res.frames, trajectory=res.trajectory, world=to_world(res.frames, res.trajectory),
           controls=controls.astype(np.float32), history_poses=hist_p, history_controls=hist_c,
           seed=np.int64(args.seed), sampler=json.dumps(res.sampler.to_dict()),
           frames_per_step=np.int64(res.frames_per_step), skeleton=json.dumps(m.skeleton.to_dict()),
           fps=np.float64(m.fps), model=json.dumps(m.model), **styled)
    return 0


def _reconstruct(args, bundle) -> int:
    from model.runtime.reconstruction import reconstruct

    m = bundle.manifest
    truth, ctl = load_clip(args.input, m.pose_dim)
    F, J = truth.shape[0], m.skeleton.num_joints
    removed = missing_mask(args.missing, m.skeleton, F)  # (F, J)
    damaged = truth.copy()
    damaged.reshape(F, J, 3)[removed] = np.nan
    if removed.all():
        raise SystemExit("--missing: removes every joint of every frame; nothing is left to reconstruct from")
    sampler = sampler_from_args(args, m)
    res = reconstruct(bundle, damaged, ctl, method=args.method, seed=args.seed, sampler=sampler,
                      frames_per_step=args.frames_per_step)
    err = np.linalg.norm((res.poses - truth).reshape(F, J, 3), axis=-1)[res.filled]  # (n_filled,)
    log.info("reconstructed %d missing joints (%s): mean position error %.2f cm", int(res.filled.sum()),
             args.method, float(err.mean() * m.skeleton.unit_cm) if err.size else 0.0)
    if _is_bvh(args.out):
        from model.runtime.trajectory import frame_states

        _write_bvh(args.out, m, res.poses, frame_states(ctl), ~res.filled)
        return 0
    _write(args.out, poses=res.poses, filled=res.filled, input=damaged, truth=truth, controls=ctl,
           method=args.method, seed=np.int64(args.seed), sampler=json.dumps(sampler.to_dict()),
           skeleton=json.dumps(m.skeleton.to_dict()), fps=np.float64(m.fps), model=json.dumps(m.model))
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``args.command`` ("generate" or "reconstruct"); returns the exit status."""
    from model.runtime.bundle import BundleError, load_bundle, resolve_bundle

    if args.threads < 0:
        raise SystemExit(f"--threads: expected an integer >= 0 (0: one per core), got {args.threads}")
    try:
        bundle = load_bundle(resolve_bundle(args.bundle), intra_threads=args.threads)
    except BundleError as e:
        log.error("%s", e)
        return 1
    try:
        if args.command == "generate":
            return _generate(args, bundle)
        return _reconstruct(args, bundle)
    except ValueError as e:
        log.error("%s", e)
        return 2
