"""The evaluation protocol of the paper's Tables I and II, batched over clips and seeds.

Test clips are the test part of a split of a prepared clip file: by segment (``split="segment"``,
the training's split, so never trained on), or by take (``split="take"``: whole source takes, so
no test clip shares a take with a training clip of a model trained on that split). Each clip is
conditioned on its first T_h recorded frames and on its recorded controls, and the model
generates the rest; the recorded clips, measured by the same code, give the reference row.

- Table I ("complete"): the history is complete.
- Table II ("incomplete"): the right-arm joints of the T_h history frames are missing. The model
  generates the continuation from that incomplete context (``INCOMPLETE_CONTEXTS``: the raw
  coordinates set to 0, the paper's wording; the training mean pose; or filled by reconstruction
  first) and reconstructs the missing joints with the runtime's reconstruct, fed the same
  context (``RECONSTRUCTION_FEEDS``): raw zeros for the "zero" context, the mean pose otherwise.

Every clip is sampled with ``seeds`` seeds; one model call takes all clips and seeds together.
Metrics are computed per seed over all test clips, then reported as mean and spread over seeds.

When the data has style labels, a styled model generates (and reconstructs) each clip in the
clip's recorded style; ``Protocol.by_style`` also measures every row on the clips of each style
alone (the recorded data's rows too), reported under each setting's ``by_style``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from model.eval import metrics as M
from model.eval.sources import Setting, Source
from model.skeleton import Skeleton

log = logging.getLogger(__name__)

METRICS = ("f_est", "v_tol95", "mu", "sigma", "f_max", "rmse", "skate", "diversity",
           "rmse_ge", "rmse_re", "pos_rmse_re", "f_est_rel", "bones_off_15", "bone_worst",
           "skate_camdm", "skate_gmd", "skate_dart", "jerk")
# Table II's generation context: what the missing right-arm values of the history become.
INCOMPLETE_CONTEXTS = {
    "zero": "missing joints set to zero (raw coordinates 0, the paper's wording)",
    "mean": "missing joints replaced by the training mean pose (0 after normalization)",
    "reconstructed": "missing joints filled by reconstruction first",
}
# What Table II's reconstruction (RMSE_re) is fed in place of the missing joints, per context.
# "mean" is the runtime's reconstruct as the service runs it (missing values are 0 in normalized
# space); "zero" feeds its forward pass the raw zeros of the generation context (``_reconstruct_history``).
# The "reconstructed" context is the mean-fed reconstruction itself.
RECONSTRUCTION_FEEDS = {"zero": "zero", "mean": "mean", "reconstructed": "mean"}
RECONSTRUCTION_DESCRIPTIONS = {
    "zero": "reconstruction fed the missing joints as raw zeros (its forward pass generates from the zeroed history)",
    "mean": "reconstruction fed the missing joints as the training mean pose (the runtime's reconstruct, "
            "missing values 0 after normalization)",
}
# How the test clips are chosen (``load_test_set``'s ``split``).
SPLITS = {
    "segment": "split by segment (the training's split: model.data.clips.split_data over the clips' segment)",
    "take": "split by take (the same split over whole takes, a clip's take being its source file)",
}
WORST_FRAMES = 8  # worst frames listed per row in report.json (the figure draws the first 4)
SEED_STRIDE = 1_000_003  # row seed = (seed0 + k) * SEED_STRIDE + clip index in the file
# The training's split (model.nn.config.TrainConfig: val_fraction, test_fraction, split_seed).
DEFAULT_VAL_FRACTION = 0.1
DEFAULT_TEST_FRACTION = 0.1
DEFAULT_SPLIT_SEED = 0


@dataclass
class TestSet:
    """Held-back clips of a prepared file (docs/CONTRACTS.md, "Prepared data file")."""

    clips: np.ndarray  # (N, T, P + 3) float32: poses then controls
    skeleton: Skeleton
    fps: float
    indices: np.ndarray  # (N,) index of each clip in the file
    sources: list[str]  # source file name per clip
    file: str  # the data file's name (no directory)
    split: str = "segment"  # how the clips were chosen (SPLITS)
    # Part ("train", "val", "test") of each clip in the training's segment split (the same
    # fractions and seed): "train" = a model trained on that split has trained on the clip.
    training_parts: list[str] | None = None
    styles: list[str] | None = None  # the recorded style of each clip (a labelled file), else None

    @property
    def poses(self) -> np.ndarray:
        return self.clips[..., : self.skeleton.pose_dim]

    @property
    def controls(self) -> np.ndarray:
        return self.clips[..., self.skeleton.pose_dim:]


SPLIT_PARTS = ("train", "val", "test")  # the parts of the training's segment split, in split()'s order


def split_parts(data, fractions: tuple[float, float, float], seed: int):
    """The training's (train, val, test) clip indices, as ``model.nn.data.split_clips`` makes them:
    ``model.data.clips.split_data`` over a ``PreparedData`` (whole takes, stratified by content and
    style when labelled; ``model.data.clips.split`` by segment where ``split_data`` does not exist
    yet), ``model.data.clips.split`` over a bare segment array (a file without the metadata)."""
    from model.data import clips

    if isinstance(data, np.ndarray):
        return clips.split(data, fractions, seed)
    split_data = getattr(clips, "split_data", None)
    if split_data is None:
        return clips.split(np.asarray(data.segment), fractions, seed)
    return split_data(data, fractions, seed)


def test_indices(
    segment,
    val_fraction: float = DEFAULT_VAL_FRACTION,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    seed: int = DEFAULT_SPLIT_SEED,
    part: str = "test",
) -> np.ndarray:
    """Indices of the test clips: the test part of the training's split (``part="val"``: its
    validation part, where thresholds are tuned without touching the test clips).

    ``segment``: the file's ``PreparedData`` (``model.data.dataset``), split by take and, when it
    has style labels, stratified as training splits it; or its (N,) segment array, split by
    segment (``model.data.clips.split(segment, (1 - val - test, val, test), seed)``, the split of
    unlabelled data). With the training's fractions and seed, evaluation holds back the same whole
    takes, never trained on.
    """
    if not 0.0 < test_fraction < 1.0 or not 0.0 <= val_fraction < 1.0 - test_fraction:
        raise ValueError(f"split fractions: expected 0 < test < 1 and 0 <= val < 1 - test, "
                         f"got {val_fraction}, {test_fraction}")
    if part not in SPLIT_PARTS:
        raise ValueError(f"part: expected one of {SPLIT_PARTS}, got {part!r}")
    by = segment if hasattr(segment, "segment") else np.asarray(segment)
    parts = split_parts(by, (1.0 - val_fraction - test_fraction, val_fraction, test_fraction), seed)
    return np.asarray(parts[SPLIT_PARTS.index(part)], dtype=np.int64)


def load_test_set(
    path: str | Path,
    max_clips: int | None = None,
    val_fraction: float = DEFAULT_VAL_FRACTION,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    seed: int = DEFAULT_SPLIT_SEED,
    all_clips: bool = False,
    part: str = "test",
    split: str = "segment",
) -> TestSet:
    """Read a prepared clip file and keep its test clips (or every clip with ``all_clips``, or
    another part of the split with ``part``).

    Args:
        path: the ``.npz`` written by ``modiff prepare``.
        max_clips: keep at most this many test clips, spread evenly over the split.
        val_fraction, test_fraction, seed: the split's fractions and seed (``test_indices``).
        split: "segment" (the training's split) or "take": the same split over whole takes (a
            clip's take is its ``source``), so a test take has no clip in the training part.
            ``TestSet.training_parts`` says where each kept clip lies in the training's segment
            split (the same fractions and seed), i.e. whether a model trained on it saw the clip.
    """
    from model.data.dataset import PreparedData

    if split not in SPLITS:
        raise ValueError(f"split: expected one of {list(SPLITS)}, got {split!r}")
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        clips = np.asarray(z["clips"], np.float32)
        skeleton = Skeleton.from_dict(json.loads(str(z["skeleton"])))
        fps = float(z["fps"])
        segment = np.asarray(z["segment"]) if "segment" in z else np.arange(len(clips))
        names = [str(s) for s in z["source"]] if "source" in z else [""] * len(clips)
        labels = {k: z[k].astype(str) for k in ("style", "content") if k in z}
        start = np.asarray(z["start"]) if {"segment", "source", "start"} <= set(z.files) else None
    if clips.ndim != 3 or clips.shape[2] != skeleton.pose_dim + 3:
        raise ValueError(f"{path.name}: clips: expected (N, T, {skeleton.pose_dim + 3}), got {clips.shape}")
    if split == "take" and not any(names):
        raise ValueError(f"{path.name}: no `source` per clip, so no takes to split by (use the segment split)")
    groups = segment if split == "segment" else take_index(names)

    def split_by(group: np.ndarray):
        if start is None:  # a bare clip file: split by the groups alone
            return group
        # a prepared file: split as training splits it, with the groups as its segments
        return PreparedData(clips, skeleton, fps, np.asarray(names), group, start, **labels)

    idx = np.arange(len(clips)) if all_clips else test_indices(split_by(groups), val_fraction, test_fraction, seed,
                                                               part)
    if len(idx) == 0:
        raise ValueError(f"{path.name}: the {part} split is empty ({len(np.unique(groups))} {split}s)")
    if max_clips is not None and max_clips < len(idx):
        idx = idx[np.unique(np.linspace(0, len(idx) - 1, max_clips).round().astype(int))]
    training = split_parts(split_by(segment), (1.0 - val_fraction - test_fraction, val_fraction, test_fraction), seed)
    part_of = {int(i): name for name, members in zip(SPLIT_PARTS, training) for i in members}
    styles = [str(labels["style"][i]) for i in idx] if "style" in labels else None
    return TestSet(clips[idx], skeleton, fps, idx, [names[i] for i in idx], path.name, split=split,
                   training_parts=[part_of[int(i)] for i in idx], styles=styles)


def take_index(names) -> np.ndarray:
    """(N,) index of each clip's take: the take is the clip's source file, which all the
    segments cut from one take share (a looped cycle is one segment and one take)."""
    return np.unique(np.asarray(names).astype(str), return_inverse=True)[1].astype(np.int64)


@dataclass(frozen=True)
class Protocol:
    """Options of an evaluation (all recorded in report.json)."""

    seeds: int = 3  # samples per clip (paired across models: the same seeds for every model)
    seed0: int = 0  # first seed
    horizon: int | None = None  # frames to generate after the history (None: the rest of the clip)
    v_tols: tuple[float, ...] = tuple(float(v) for v in M.DEFAULT_V_TOLS)  # sweep, cm/s
    fraction: float = M.DEFAULT_FRACTION  # 0.95 for v_tol^95
    min_frames: int = 1  # shortest footstep, in speed samples
    skate_height_cm: float = M.DEFAULT_SKATE_HEIGHT_CM
    incomplete: bool = True  # also run Table II
    # Table II generation context (INCOMPLETE_CONTEXTS): "zero" (the paper's "set to zero": raw
    # coordinates 0), "mean" (the training mean pose, 0 after normalization; milder) or
    # "reconstructed" (filled by reconstruct first). ``extra_contexts``: further Table II variants,
    # reported beside it under "incomplete_<context>".
    incomplete_context: str = "zero"
    extra_contexts: tuple[str, ...] = ()
    by_style: bool = False  # also measure every row on the clips of each recorded style (labelled data)

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ValueError(f"seeds: expected >= 1, got {self.seeds}")
        for c in (self.incomplete_context, *self.extra_contexts):
            if c not in INCOMPLETE_CONTEXTS:
                raise ValueError(f"incomplete_context: expected one of {list(INCOMPLETE_CONTEXTS)}, got {c!r}")
        if len({self.incomplete_context, *self.extra_contexts}) != 1 + len(self.extra_contexts):
            raise ValueError("incomplete_context: each context at most once")

    @property
    def conditions(self) -> list[tuple[str, str]]:
        """(report key, context) of every Table II variant: "incomplete" first."""
        if not self.incomplete:
            return []
        return [("incomplete", self.incomplete_context)] + [(f"incomplete_{c}", c) for c in self.extra_contexts]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["v_tols"] = list(self.v_tols)
        d["extra_contexts"] = list(self.extra_contexts)
        return d


@dataclass
class Measurement:
    """Metrics of one model (or the recorded data) under one setting and condition, per seed."""

    label: str
    recorded: bool = False
    per_seed: dict[str, list] = field(default_factory=dict)  # metric -> one value per seed
    curves: list[np.ndarray] = field(default_factory=list)  # per seed: footsteps over the sweep
    per_bone: list[np.ndarray] = field(default_factory=list)  # per seed: (B,) bone RMSE
    f_est_per_clip: list[list[int]] = field(default_factory=list)
    peaked: list[bool] = field(default_factory=list)  # per seed: did the footstep curve peak in the sweep
    extra: dict = field(default_factory=dict)

    def add_footsteps(self, steps: M.FootstepSummary, per_bone: np.ndarray) -> None:
        self.curves.append(steps.curve)
        self.per_bone.append(per_bone)
        self.f_est_per_clip.append(steps.per_clip.tolist())
        self.peaked.append(steps.peaked)

    def add(self, values: dict) -> None:
        for k, v in values.items():
            self.per_seed.setdefault(k, []).append(v)

    def summary(self) -> dict:
        """JSON-ready: mean, std and per-seed values of each metric, the mean curve, per-bone RMSE."""
        out = {"model": self.label, "recorded": self.recorded, "metrics": {}}
        for k in METRICS:
            values = self.per_seed.get(k)
            if values is None:
                continue
            mean, std = M.mean_std(values)
            out["metrics"][k] = {"mean": _num(mean), "std": _num(std), "per_seed": [_num(v) for v in values]}
        if self.curves:
            c = np.asarray(self.curves, np.float64)
            out["curve"] = {"mean": c.mean(0).tolist(), "std": c.std(0).tolist()}
        if self.per_bone:
            out["per_bone_rmse"] = np.asarray(self.per_bone).mean(0).tolist()
        if self.f_est_per_clip:
            out["f_est_per_clip"] = self.f_est_per_clip
        if self.peaked:
            mean_curve = np.asarray(self.curves, np.float64).mean(0)
            out["footstep_curve"] = {
                "peaked_per_seed": [bool(x) for x in self.peaked], "mean_curve_peaked": M.curve_peaked(mean_curve),
                "not_peaked_seeds": int(sum(not x for x in self.peaked)),
            }
        out.update(self.extra)
        return out


def measure_motion(
    poses: np.ndarray,
    controls: np.ndarray,
    start: int,
    reference: np.ndarray,
    skeleton: Skeleton,
    fps: float,
    protocol: Protocol,
) -> tuple[dict, M.FootstepSummary, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Footstep, bone-length and skating metrics of frames ``start ..`` of full clips.

    Args:
        poses: ``(N, T, P)`` history followed by the frames to measure. controls: ``(N, T, 3)``.
        start: first measured frame (T_h); its heel speed uses frame ``start - 1``, so the seam
            between history and generation is measured too.
        reference: ``(N, B)`` recorded bone lengths (cm).
    Returns:
        (metrics, footstep summary, per-bone RMSE, (frame error, bone) ``(N, T - start)`` each:
        the worst relative bone error of every measured frame and its bone).
    """
    world = M.world_positions(poses, controls)  # (N, T, J, 3)
    seam = world[:, max(start - 1, 0):]  # the measured frames and the last history frame
    speeds = M.heel_speeds(world, skeleton, fps)[:, max(start - 1, 0):]  # (N, F, H)
    steps = M.footstep_analysis(speeds, fps, np.asarray(protocol.v_tols), protocol.fraction, protocol.min_frames)
    rmse, per_bone = M.bone_length_errors(poses[:, start:], reference, skeleton)
    frame_err = M.frame_bone_errors(poses[:, start:], reference, skeleton)
    skate = M.foot_skate(seam, skeleton, fps, protocol.skate_height_cm)
    values = {"f_est": steps.f_est, "v_tol95": steps.v_tol95, "mu": steps.mu, "sigma": steps.sigma,
              "f_max": steps.f_max, "rmse": rmse, "skate": skate, **M.bone_frame_summary(frame_err[0]),
              "skate_camdm": M.skate_camdm(seam, skeleton), "skate_gmd": M.skate_gmd(seam, skeleton, fps),
              "skate_dart": M.skate_dart(seam, skeleton, fps), "jerk": M.jerk(seam, skeleton.unit_cm, fps)}
    return values, steps, per_bone, frame_err


@dataclass
class EvalResult:
    """What ``evaluate`` returns: the JSON-ready report and example motions for the figures."""

    report: dict
    examples: dict = field(default_factory=dict)  # (setting slug, condition) -> {label: (T, P) poses}
    controls: np.ndarray | None = None  # (T, 3) controls of the example clip
    # (setting slug, condition) -> {label: [(recorded (P,), generated (P,), caption)]}, worst first
    worst: dict = field(default_factory=dict)


def row_seeds(indices: np.ndarray, seeds: int, seed0: int = 0) -> np.ndarray:
    """``(K, N)`` seeds: sample k of clip n (file index i) uses ``(seed0 + k) * SEED_STRIDE + i``."""
    k = np.arange(seeds)[:, None] + seed0
    return ((k * SEED_STRIDE + np.asarray(indices)[None, :]) % (2**53)).astype(np.int64)


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc="modiff eval", unit="call")


@dataclass
class _Inputs:
    """The arrays every model of one evaluation is measured on (``_inputs``)."""

    poses: np.ndarray  # (N, T_h + F, P) recorded poses: history, then the frames to generate
    controls: np.ndarray  # (N, T_h + F, 3) recorded controls
    reference: np.ndarray  # (N, B) recorded bone lengths (cm), whole clips
    seeds: np.ndarray  # (K, N) row seeds
    arm: list[int]  # the right-arm joints, missing in Table II's history
    arm_cols: np.ndarray  # (P,) bool: their pose values
    arm_bones: list[int]  # the bones whose child joint is missing
    T_h: int
    F: int
    skeleton: Skeleton
    fps: float
    indices: np.ndarray  # (N,) clip index in the file
    styles: list[str] | None = None  # (N,) each clip's recorded style (labelled data), else None

    @property
    def bone_names(self) -> list[str]:
        sk = self.skeleton
        return [f"{sk.joints[p]}-{sk.joints[c]}" for p, c in sk.bones()]


def evaluate(
    test: TestSet,
    sources: list[Source],
    settings: list[Setting],
    protocol: Protocol = Protocol(),
    progress: bool = True,
) -> EvalResult:
    """Run the protocol for every source and setting.

    Args:
        test: the held-back clips. sources: models (bundles or runs), sharing T_h and skeleton.
        settings: sampler settings; every model is run under each.
        protocol: seeds, horizon and metric options.
        progress: show a tqdm bar (one tick per model call).
    Returns:
        An ``EvalResult`` whose ``report`` is written as report.json.
    """
    if not sources:
        raise ValueError("evaluate: no model to evaluate (give --bundle or --run)")
    inp = _inputs(test, protocol, _history_frames(test, sources))
    _check_styles(test, sources)
    if protocol.by_style and inp.styles is None:
        raise ValueError(f"{test.file}: by style: the data has no style labels")
    recorded, recorded_peak = _recorded_row(inp, protocol)
    bar = _progress(len(settings) * sum(_calls(s, protocol) for s in sources), progress)
    results, examples, worst = [], {}, {}
    try:
        for setting in settings:
            results.append(_evaluate_setting(setting, sources, recorded, recorded_peak, inp, protocol, bar,
                                             examples, worst))
    finally:
        if bar is not None:
            bar.close()
    report = {
        "data": _data_section(test, inp),
        "protocol": protocol.to_dict(),
        "bones": inp.bone_names,
        "models": [s.describe() for s in sources],
        "settings": results,
    }
    return EvalResult(report, examples, inp.controls[0], worst)


def _history_frames(test: TestSet, sources: list[Source]) -> int:
    """The models' common T_h, after checking that each fits the data (skeleton, fps), with a
    warning for a model whose training data or test split may differ from this test set."""
    sk, fps = test.skeleton, test.fps
    for s in sources:
        if s.skeleton.pose_dim != sk.pose_dim or s.skeleton.joints != sk.joints:
            raise ValueError(f"{s.label}: skeleton {s.skeleton.name} does not match the data's {sk.name}")
        if abs(s.fps - fps) > 1e-6:
            raise ValueError(f"{s.label}: {s.fps} fps but the data has {fps}")
        if s.data_file and s.data_file != test.file:
            log.warning("%s was trained on %s, evaluated on %s: its test split may have been trained on",
                        s.label, s.data_file, test.file)
        if s.test_indices is not None and not set(test.indices.tolist()) <= set(s.test_indices):
            log.warning("%s: %d evaluated clips are not in its run's own test split", s.label,
                        len(set(test.indices.tolist()) - set(s.test_indices)))
    t_hs = {s.history_frames for s in sources}
    if len(t_hs) != 1:
        raise ValueError(f"models differ in history length T_h {sorted(t_hs)}: the reference rows would differ")
    return t_hs.pop()


def _inputs(test: TestSet, protocol: Protocol, T_h: int) -> _Inputs:
    """The recorded frames, reference bone lengths, row seeds and Table II's missing arm."""
    sk = test.skeleton
    N, T, P = test.poses.shape
    F = T - T_h if protocol.horizon is None else min(int(protocol.horizon), T - T_h)
    if F < 1:
        raise ValueError(f"clips of {T} frames leave nothing to generate after T_h = {T_h}")
    arm = M.right_arm_joints(sk)
    arm_cols = np.zeros(P, bool)
    for j in arm:
        arm_cols[3 * j: 3 * j + 3] = True
    return _Inputs(
        poses=test.poses[:, : T_h + F].astype(np.float64), controls=test.controls[:, : T_h + F].astype(np.float64),
        reference=M.reference_bone_lengths(test.poses, sk),
        seeds=row_seeds(test.indices, protocol.seeds, protocol.seed0),
        arm=arm, arm_cols=arm_cols, arm_bones=M.bones_touching(sk, arm), T_h=T_h, F=F, skeleton=sk, fps=test.fps,
        indices=test.indices, styles=list(test.styles) if test.styles is not None else None,
    )


def style_groups(inp: _Inputs) -> dict[str, np.ndarray]:
    """Style name -> (n,) positions of its clips among the test clips, in sorted style order
    (empty for data without style labels)."""
    if inp.styles is None:
        return {}
    labels = np.asarray(inp.styles)
    return {name: np.flatnonzero(labels == name) for name in sorted(set(inp.styles))}


def _subset(inp: _Inputs, keep: np.ndarray) -> _Inputs:
    """The inputs of the test clips at positions ``keep`` (their seeds unchanged)."""
    return dataclasses.replace(
        inp, poses=inp.poses[keep], controls=inp.controls[keep], reference=inp.reference[keep],
        seeds=inp.seeds[:, keep], indices=inp.indices[keep],
        styles=None if inp.styles is None else [inp.styles[i] for i in keep])


def _row_styles(src: Source, inp: _Inputs, K: int) -> list[str] | None:
    """The style of every (seed, clip) row, seed-major as the batches are, for a styled model on
    labelled data (each clip in its recorded style); None otherwise (the calls get no style)."""
    if not getattr(src, "styles", ()) or inp.styles is None:
        return None
    return list(inp.styles) * K


def _check_styles(test: TestSet, sources: list[Source]) -> None:
    """Every recorded style of the test clips must be one a styled model takes."""
    if test.styles is None:
        return
    for s in sources:
        names = tuple(getattr(s, "styles", ()) or ())
        unknown = sorted(set(test.styles) - set(names))
        if names and unknown:
            raise ValueError(f"{s.label}: the test clips' styles {unknown} are not styles of this model "
                             f"({', '.join(names)})")


def _recorded_row(inp: _Inputs, protocol: Protocol) -> tuple[Measurement, float]:
    """The recorded data's row (the same code on the same frames) and its peak footstep count
    (f_est_rel = f_est / this)."""
    recorded = Measurement("Recorded data", recorded=True)
    values, steps, per_bone, (frame_err, frame_bone) = measure_motion(
        inp.poses, inp.controls, inp.T_h, inp.reference, inp.skeleton, inp.fps, protocol)
    values["f_est_rel"] = _ratio(steps.f_est, steps.f_max)
    recorded.add(values)
    recorded.add_footsteps(steps, per_bone)
    recorded.extra["worst_frames"] = _worst_list(frame_err[None], frame_bone[None], None, inp.indices, inp.T_h,
                                                 inp.skeleton)
    return recorded, steps.f_max


def _feeds(src: Source, protocol: Protocol) -> list[str]:
    """The reconstructions Table II needs from ``src`` (``RECONSTRUCTION_FEEDS``), "mean" first:
    the mean-fed one always (the service's; the "reconstructed" context is it), the zero-fed one
    when the "zero" context is measured. None for a source that cannot reconstruct."""
    if not (protocol.incomplete and src.can_reconstruct):
        return []
    return ["mean"] + (["zero"] if any(c == "zero" for _, c in protocol.conditions) else [])


def _calls(src: Source, protocol: Protocol) -> int:
    """Model calls per setting for ``src``: one generate, and for Table II one reconstruct fed
    the mean pose and two (forward, then backward) fed raw zeros."""
    return 1 + sum({"mean": 1, "zero": 2}[f] for f in _feeds(src, protocol))


def _evaluate_setting(setting, sources, recorded, recorded_peak, inp, protocol, bar, examples, worst) -> dict:
    """report.json's entry of one setting: Table I ("complete") and each Table II condition."""
    conditions = ["complete"] + [key for key, _ in protocol.conditions]
    rows_of = {c: [recorded] for c in conditions}
    groups = style_groups(inp) if protocol.by_style else {}
    # per style: the recorded row of the style's clips and its peak count, then each model's rows
    style_recorded = {name: _recorded_row(_subset(inp, keep), protocol) for name, keep in groups.items()}
    style_rows = {name: {c: [style_recorded[name][0]] for c in conditions} for name in groups}
    for c in conditions:
        examples[(setting.slug, c)] = {"Recorded data": inp.poses[0]}
        worst[(setting.slug, c)] = {}
    for src in sources:
        rows, per_style = _evaluate_source(src, setting, protocol, inp, bar, examples, worst, recorded_peak,
                                           {name: (keep, style_recorded[name][1]) for name, keep in groups.items()})
        for c in conditions:
            rows_of[c].append(rows[c])
            for name in groups:
                style_rows[name][c].append(per_style[name][c])
    entry = {"setting": setting.to_dict(), "label": setting.label, "slug": setting.slug}
    entry.update(_condition_entries(rows_of, protocol))
    if groups:
        entry["by_style"] = [{"style": name, "clips": int(len(keep)), "clip_indices": inp.indices[keep].tolist(),
                              **_condition_entries(style_rows[name], protocol)} for name, keep in groups.items()]
    return entry


def _condition_entries(rows_of: dict, protocol: Protocol) -> dict:
    """report.json's "complete" and Table II entries of one setting from its rows (recorded first)."""
    out = {"complete": {"rows": [r.summary() for r in rows_of["complete"]]}}
    for key, context in protocol.conditions:
        inc = [r.summary() for r in rows_of[key]]
        for metric in ("rmse_ge", "rmse_re", "pos_rmse_re"):
            inc[0]["metrics"][metric] = {"mean": None, "std": None, "per_seed": []}
        feed = RECONSTRUCTION_FEEDS[context]
        out[key] = {"context": context, "description": INCOMPLETE_CONTEXTS[context], "rows": inc,
                    "reconstruction": feed, "reconstruction_description": RECONSTRUCTION_DESCRIPTIONS[feed]}
    return out


def _data_section(test: TestSet, inp: _Inputs) -> dict:
    """report.json's ``data``: the file, the clips and what Table II leaves out."""
    sk = test.skeleton
    parts = test.training_parts or []
    return {"file": test.file, "clips": int(len(test.indices)), "clip_indices": test.indices.tolist(),
            "sources": sorted(set(test.sources)),
            "split": test.split, "split_description": SPLITS.get(test.split, test.split),
            # where the clips lie in the training's segment split (same fractions and seed):
            # "train" = a model trained on that split (the shipped default) has trained on them
            "training_split": {name: [int(i) for i, q in zip(test.indices, parts) if q == name]
                               for name in SPLIT_PARTS} if parts else None,
            "frames": int(inp.T_h + inp.F), "history_frames": int(inp.T_h), "generated_frames": int(inp.F),
            "fps": test.fps, "skeleton": sk.name, "unit_cm": sk.unit_cm,
            "missing_joints": [sk.joints[j] for j in inp.arm],
            # clips per recorded style (None: the data has no style labels)
            "styles": None if test.styles is None else {name: int(len(keep))
                                                        for name, keep in style_groups(inp).items()},
            "heel_joints": [sk.joints[j] for j in sk.heels], "toe_joints": [sk.joints[j] for j in sk.toes]}


def _evaluate_source(src, setting, protocol, inp, bar, examples, worst, recorded_peak, groups=None):
    """Table I (and II) rows of one model under one setting: ({condition key: Measurement},
    {style: {condition key: Measurement}} of ``groups``, style -> (clip positions, the style's
    recorded peak count))."""
    K, N = inp.seeds.shape
    P = inp.poses.shape[-1]
    T_h, F = inp.T_h, inp.F
    run_as = setting.concrete(src)  # "default" -> this model's own sampler
    hist = np.broadcast_to(inp.poses[None, :, :T_h], (K, N, T_h, P)).reshape(K * N, T_h, P)
    ctl = np.broadcast_to(inp.controls[None], (K,) + inp.controls.shape).reshape(K * N, T_h + F, 3)
    flat_seeds = inp.seeds.reshape(-1)
    styles = _row_styles(src, inp, K)  # each clip in its recorded style (a styled model), else None
    conditions = [("complete", None)] + protocol.conditions

    filled = {feed: _reconstruct_history(src, run_as, inp, ctl, flat_seeds, bar, feed, styles)
              for feed in _feeds(src, protocol)}  # RECONSTRUCTION_FEEDS -> (K*N, T_h, P)
    contexts = [hist] + [_incomplete_history(src, hist, context, filled.get("mean"), inp.arm_cols)
                         for _, context in conditions[1:]]
    generated = _generate(src, run_as, contexts, ctl, flat_seeds, F, bar, styles).reshape(len(contexts), K, N, F, P)

    per_style = {}
    for name, (keep, peak) in (groups or {}).items():
        sub = _subset(inp, keep)
        per_style[name] = {}
        for c, (condition, context) in enumerate(conditions):
            rec = filled.get(RECONSTRUCTION_FEEDS[context]) if context else None
            if rec is not None:
                rec = rec.reshape(K, N, T_h, P)[:, keep].reshape(K * len(keep), T_h, P)
            row, _, _ = _measure_generated(src, condition, generated[c][:, keep], rec, sub, protocol, peak)
            row.extra["sampler"] = {**run_as.to_dict(), "label": run_as.label}
            per_style[name][condition] = row

    rows = {}
    for c, (condition, context) in enumerate(conditions):
        rec = filled.get(RECONSTRUCTION_FEEDS[context]) if context else None  # this condition's reconstruction
        row, errs, which = _measure_generated(src, condition, generated[c], rec, inp, protocol, recorded_peak)
        row.extra["sampler"] = {**run_as.to_dict(), "label": run_as.label}
        row.extra["worst_frames"] = _worst_list(errs, which, inp.seeds, inp.indices, T_h, inp.skeleton)
        gen = generated[c]
        worst[(setting.slug, condition)][src.label] = [
            (inp.poses[n, T_h + f], gen[k, n, f], f"clip {inp.indices[n]}, seed {inp.seeds[k, n]}, frame {T_h + f}: "
                                                  f"{errs[k, n, f]:.0%} off")
            for k, n, f in M.worst_frames(errs, 4)]
        example = np.concatenate([inp.poses[0, :T_h], gen[0, 0]], axis=0)
        if condition != "complete":
            example[:T_h] = rec[0] if rec is not None else contexts[c][0]  # reconstructed arm in green
        examples[(setting.slug, condition)][src.label] = example
        rows[condition] = row
    return rows, per_style


def _reconstruct_history(src, run_as, inp: _Inputs, ctl, flat_seeds, bar, feed: str = "mean",
                         styles: list[str] | None = None) -> np.ndarray:
    """Table II's reconstruction (``RMSE_re``): ``(K*N, T_h, P)`` history frames with the right arm
    filled by ``src.reconstruct``.

    The window: the T_h past frames with the right arm missing, then T_h frames to come (all
    missing) under their recorded controls: the paper generates those forward, reverses time and
    fills the holes (Sec. III-E). ``feed`` "mean": one call, the missing values fed as the mean
    pose (the runtime's reconstruct). ``feed`` "zero": the same procedure with the forward pass
    fed raw zeros, in two calls: (1) the forward pass alone, from the history with its arm set to
    0 and observed; (2) the window with the arm missing and those forward frames observed, whose
    forward pass then keeps the observed frames and whose backward pass fills the arm. The row's
    noise draws are the mean-fed call's (a row's forward and backward jobs draw the same noise
    whatever their context), so the two feeds differ in what the forward pass saw only.
    ``styles``: each row's style (a styled model on labelled data), else None.
    """
    K, N = inp.seeds.shape
    P, T_h = inp.poses.shape[-1], inp.T_h
    W = min(2 * T_h, T_h + inp.F)
    window = np.broadcast_to(inp.poses[None, :, :W], (K, N, W, P)).reshape(K * N, W, P).astype(np.float32).copy()
    window[:, T_h:] = np.nan
    controls = ctl[:, :W].astype(np.float32)
    if feed == "zero":
        forward = window.copy()
        forward[:, :T_h, inp.arm_cols] = 0.0
        t0 = time.perf_counter()
        ahead = np.asarray(_call(src.reconstruct, styles, forward, controls, flat_seeds, run_as), np.float32)
        _tick(bar, f"{src.label}: reconstruct, forward pass from raw zeros", t0)
        window[:, T_h:] = ahead[:, T_h:W]
    window[:, :T_h, inp.arm_cols] = np.nan
    t0 = time.perf_counter()
    out = _call(src.reconstruct, styles, window, controls, flat_seeds, run_as)
    _tick(bar, f"{src.label}: reconstruct" + (", backward pass" if feed == "zero" else ""), t0)
    return np.asarray(out, np.float64)[:, :T_h]


def _incomplete_history(src, hist: np.ndarray, context: str, filled, arm_cols: np.ndarray) -> np.ndarray:
    """The ``(K*N, T_h, P)`` history that Table II's generation under ``context`` starts from."""
    if context == "reconstructed" and filled is None:
        log.warning("%s cannot reconstruct: its reconstructed Table II context is the mean-pose one", src.label)
        context = "mean"
    if context == "reconstructed":
        return filled
    damaged = hist.copy()
    # "zero": the paper's "set to zero" (raw coordinates 0). "mean": the training mean pose,
    # which the network sees as 0 after normalization: milder, and not what diffusion data
    # dropout trains on (dropout feeds the forward-diffused context x_s, Sec. III-D).
    damaged[:, :, arm_cols] = 0.0 if context == "zero" else src.pose_mean[arm_cols]
    return damaged


def _call(fn, styles, *args):
    """``fn(*args)``, with ``styles=`` only when there are styles (a model without styles, or
    data without labels, is called exactly as it always was)."""
    return fn(*args) if styles is None else fn(*args, styles=styles)


def _generate(src, run_as, contexts: list[np.ndarray], ctl, flat_seeds, F: int, bar,
              styles: list[str] | None = None) -> np.ndarray:
    """One generate call for every clip and seed, complete and incomplete contexts together:
    ``(len(contexts) * K * N, F, P)``; ``styles``: each (seed, clip) row's style, or None."""
    P = contexts[0].shape[-1]
    batch_hist = np.concatenate(contexts).astype(np.float32)
    batch_ctl = np.concatenate([ctl] * len(contexts)).astype(np.float32)
    batch_seeds = np.concatenate([flat_seeds] * len(contexts))
    batch_styles = None if styles is None else list(styles) * len(contexts)
    t0 = time.perf_counter()
    generated = np.asarray(_call(src.generate, batch_styles, batch_hist, batch_ctl, batch_seeds, run_as), np.float64)
    _tick(bar, f"{src.label}: generate {len(batch_seeds)} x {F} frames", t0)
    if generated.shape != (len(batch_seeds), F, P):
        raise ValueError(f"{src.label}: generate returned {generated.shape}, expected {(len(batch_seeds), F, P)}")
    return generated


def _measure_generated(src, condition: str, gen: np.ndarray, filled, inp: _Inputs, protocol: Protocol,
                       recorded_peak: float):
    """The row of one condition's generated frames ``gen`` ``(K, N, F, P)`` (and, for Table II,
    of its reconstruction ``filled`` ``(K*N, T_h, P)``, None without one); with every seed's
    per-frame bone errors and bones ``(K, N, F)``."""
    K, N = inp.seeds.shape
    T_h, sk, P = inp.T_h, inp.skeleton, inp.poses.shape[-1]
    row = Measurement(src.label)
    errs, which = [], []
    for k in range(K):
        full = np.concatenate([inp.poses[:, :T_h], gen[k]], axis=1)  # recorded history + generation
        values, steps, per_bone, (err, bone) = measure_motion(full, inp.controls, T_h, inp.reference, sk, inp.fps,
                                                              protocol)
        values["f_est_rel"] = _ratio(steps.f_est, recorded_peak)
        if condition != "complete":
            values["rmse_ge"] = values["rmse"]
            values["rmse_re"] = values["pos_rmse_re"] = float("nan")  # a source without reconstruction
            if filled is not None:
                past = filled.reshape(K, N, T_h, P)[k]
                values["rmse_re"] = M.bone_length_errors(past, inp.reference, sk, bones=inp.arm_bones)[0]
                mask = np.broadcast_to(inp.arm_cols, past.shape)
                values["pos_rmse_re"] = M.masked_rmse(past, inp.poses[:, :T_h], mask, sk.unit_cm)
        row.add(values)
        row.add_footsteps(steps, per_bone)
        errs.append(err)
        which.append(bone)
    row.per_seed["diversity"] = [M.diversity(gen, sk.unit_cm)]
    return row, np.stack(errs), np.stack(which)  # errs, which: (K, N, F)


def _worst_list(errs, which, seeds, clip_indices, T_h, sk) -> list[dict]:
    """report.json entries of the worst frames of ``errs`` ``(K, N, F)``, largest first."""
    bones = sk.bones()
    out = []
    for k, n, f in M.worst_frames(errs, WORST_FRAMES):
        p, c = bones[int(which[k, n, f])]
        out.append({"clip": int(clip_indices[n]), "seed": None if seeds is None else int(seeds[k, n]),
                    "seed_index": None if seeds is None else int(k), "generated_frame": int(f),
                    "clip_frame": int(T_h + f), "bone": f"{sk.joints[p]}-{sk.joints[c]}",
                    "rel_error": float(errs[k, n, f])})
    return out


def _ratio(a, b) -> float:
    return float(a) / float(b) if b else float("nan")


def _tick(bar, what: str, t0: float) -> None:
    log.info("%s: %.1f s", what, time.perf_counter() - t0)
    if bar is not None:
        bar.update(1)


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)
