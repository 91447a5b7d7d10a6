"""The evaluation protocol of the paper's Tables I and II, batched over clips and seeds.

Test clips are the test segments of a prepared clip file (the training's split, never trained
on). Each clip is conditioned on its first T_h recorded frames and on its recorded controls, and
the model generates the rest; the recorded clips, measured by the same code, give the reference
row.

- Table I ("complete"): the history is complete.
- Table II ("incomplete"): the right-arm joints of the T_h history frames are missing. The model
  generates the continuation from that incomplete context (``INCOMPLETE_CONTEXTS``: the raw
  coordinates set to 0, the paper's wording; the training mean pose; or filled by reconstruction
  first) and reconstructs the missing joints with the runtime's reconstruct.

Every clip is sampled with ``seeds`` seeds; one model call takes all clips and seeds together.
Metrics are computed per seed over all test clips, then reported as mean and spread over seeds.
"""

from __future__ import annotations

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
) -> TestSet:
    """Read a prepared clip file and keep its test clips (or every clip with ``all_clips``, or
    another part of the split with ``part``).

    Args:
        path: the ``.npz`` written by ``modiff prepare``.
        max_clips: keep at most this many test clips, spread evenly over the split.
        val_fraction, test_fraction, seed: the training's split (``test_indices``).
    """
    from model.data.dataset import PreparedData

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
    by = segment
    if start is not None:  # a prepared file: split as training splits it
        by = PreparedData(clips, skeleton, fps, np.asarray(names), segment, start, **labels)
    idx = np.arange(len(clips)) if all_clips else test_indices(by, val_fraction, test_fraction, seed, part)
    if len(idx) == 0:
        raise ValueError(f"{path.name}: the {part} split is empty ({len(np.unique(segment))} segments)")
    if max_clips is not None and max_clips < len(idx):
        idx = idx[np.unique(np.linspace(0, len(idx) - 1, max_clips).round().astype(int))]
    return TestSet(clips[idx], skeleton, fps, idx, [names[i] for i in idx], path.name)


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
    T_h = t_hs.pop()
    N, T, P = test.poses.shape
    F = T - T_h if protocol.horizon is None else min(int(protocol.horizon), T - T_h)
    if F < 1:
        raise ValueError(f"clips of {T} frames leave nothing to generate after T_h = {T_h}")
    K = protocol.seeds
    poses = test.poses[:, : T_h + F].astype(np.float64)  # (N, T_h + F, P)
    controls = test.controls[:, : T_h + F].astype(np.float64)
    reference = M.reference_bone_lengths(test.poses, sk)  # (N, B), whole recorded clips
    seeds = row_seeds(test.indices, K, protocol.seed0)  # (K, N)
    arm = M.right_arm_joints(sk)
    arm_bones = M.bones_touching(sk, arm)
    arm_cols = np.zeros(P, bool)
    for j in arm:
        arm_cols[3 * j: 3 * j + 3] = True

    # The recorded data: the same code on the same frames.
    recorded = Measurement("Recorded data", recorded=True)
    values, steps, per_bone, (frame_err, frame_bone) = measure_motion(poses, controls, T_h, reference, sk, fps,
                                                                      protocol)
    recorded_peak = steps.f_max  # the recorded data's peak count: f_est_rel = f_est / this
    values["f_est_rel"] = _ratio(steps.f_est, recorded_peak)
    recorded.add(values)
    recorded.add_footsteps(steps, per_bone)
    recorded.extra["worst_frames"] = _worst_list(frame_err[None], frame_bone[None], None, test.indices, T_h, sk)
    bone_names = [f"{sk.joints[p]}-{sk.joints[c]}" for p, c in sk.bones()]

    conditions = ["complete"] + [key for key, _ in protocol.conditions]
    calls = sum(1 + (protocol.incomplete and s.can_reconstruct) for s in sources)  # (reconstruct and) generate
    bar = _progress(len(settings) * calls, progress)
    results, examples, worst = [], {}, {}
    try:
        for setting in settings:
            rows_of = {c: [recorded] for c in conditions}
            for c in conditions:
                examples[(setting.slug, c)] = {"Recorded data": poses[0]}
                worst[(setting.slug, c)] = {}
            for src in sources:
                rows = _evaluate_source(src, setting, protocol, poses, controls, T_h, F, reference, seeds,
                                        arm_cols, arm_bones, sk, fps, bar, examples, worst, test.indices,
                                        recorded_peak)
                for c in conditions:
                    rows_of[c].append(rows[c])
            entry = {"setting": setting.to_dict(), "label": setting.label, "slug": setting.slug,
                     "complete": {"rows": [r.summary() for r in rows_of["complete"]]}}
            for key, context in protocol.conditions:
                inc = [r.summary() for r in rows_of[key]]
                for metric in ("rmse_ge", "rmse_re", "pos_rmse_re"):
                    inc[0]["metrics"][metric] = {"mean": None, "std": None, "per_seed": []}
                entry[key] = {"context": context, "description": INCOMPLETE_CONTEXTS[context], "rows": inc}
            results.append(entry)
    finally:
        if bar is not None:
            bar.close()
    report = {
        "data": {"file": test.file, "clips": int(N), "clip_indices": test.indices.tolist(),
                 "sources": sorted(set(test.sources)),
                 "frames": int(T_h + F), "history_frames": int(T_h), "generated_frames": int(F), "fps": fps,
                 "skeleton": sk.name, "unit_cm": sk.unit_cm, "missing_joints": [sk.joints[j] for j in arm],
                 "heel_joints": [sk.joints[j] for j in sk.heels], "toe_joints": [sk.joints[j] for j in sk.toes]},
        "protocol": protocol.to_dict(),
        "bones": bone_names,
        "models": [s.describe() for s in sources],
        "settings": results,
    }
    return EvalResult(report, examples, controls[0], worst)


def _evaluate_source(src, setting, protocol, poses, controls, T_h, F, reference, seeds, arm_cols, arm_bones,
                     sk, fps, bar, examples, worst, clip_indices, recorded_peak):
    """Table I (and II) rows of one model under one setting: {condition key: Measurement}."""
    K, N = seeds.shape
    P = poses.shape[-1]
    run_as = setting.concrete(src)  # "default" -> this model's own sampler
    hist = np.broadcast_to(poses[None, :, :T_h], (K, N, T_h, P)).reshape(K * N, T_h, P)
    ctl = np.broadcast_to(controls[None], (K,) + controls.shape).reshape(K * N, T_h + F, 3)
    flat_seeds = seeds.reshape(-1)
    conditions = [("complete", None)] + protocol.conditions

    filled = None
    if protocol.incomplete and src.can_reconstruct:
        # Reconstruction window: the T_h past frames with the right arm missing, then T_h frames
        # to come (all missing) under their recorded controls: the paper generates those forward,
        # reverses time and fills the holes (Sec. III-E).
        W = min(2 * T_h, T_h + F)
        window = np.broadcast_to(poses[None, :, :W], (K, N, W, P)).reshape(K * N, W, P).astype(np.float32).copy()
        window[:, :T_h, arm_cols] = np.nan
        window[:, T_h:] = np.nan
        t0 = time.perf_counter()
        out = src.reconstruct(window, ctl[:, :W].astype(np.float32), flat_seeds, run_as)
        _tick(bar, f"{src.label}: reconstruct", t0)
        filled = np.asarray(out, np.float64)[:, :T_h]  # (K*N, T_h, P)

    # One generate call for every clip and seed, complete and incomplete contexts together.
    contexts = [hist]
    for _, context in conditions[1:]:
        if context == "reconstructed" and filled is None:
            log.warning("%s cannot reconstruct: its reconstructed Table II context is the mean-pose one", src.label)
            context = "mean"
        if context == "reconstructed":
            contexts.append(filled)
            continue
        damaged = hist.copy()
        # "zero": the paper's "set to zero" (raw coordinates 0). "mean": the training mean pose,
        # which the network sees as 0 after normalization: milder, and not what diffusion data
        # dropout trains on (dropout feeds the forward-diffused context x_s, Sec. III-D).
        damaged[:, :, arm_cols] = 0.0 if context == "zero" else src.pose_mean[arm_cols]
        contexts.append(damaged)
    batch_hist = np.concatenate(contexts).astype(np.float32)
    batch_ctl = np.concatenate([ctl] * len(contexts)).astype(np.float32)
    batch_seeds = np.concatenate([flat_seeds] * len(contexts))
    t0 = time.perf_counter()
    generated = np.asarray(src.generate(batch_hist, batch_ctl, batch_seeds, run_as), np.float64)
    _tick(bar, f"{src.label}: generate {len(batch_seeds)} x {F} frames", t0)
    if generated.shape != (len(batch_seeds), F, P):
        raise ValueError(f"{src.label}: generate returned {generated.shape}, expected {(len(batch_seeds), F, P)}")
    generated = generated.reshape(len(contexts), K, N, F, P)

    rows = {}
    for c, (condition, _) in enumerate(conditions):
        row = Measurement(src.label)
        gen = generated[c]  # (K, N, F, P)
        errs, which = [], []
        for k in range(K):
            full = np.concatenate([poses[:, :T_h], gen[k]], axis=1)  # recorded history + generation
            values, steps, per_bone, (err, bone) = measure_motion(full, controls, T_h, reference, sk, fps, protocol)
            values["f_est_rel"] = _ratio(steps.f_est, recorded_peak)
            if condition != "complete":
                values["rmse_ge"] = values["rmse"]
                values["rmse_re"] = values["pos_rmse_re"] = float("nan")  # a source without reconstruction
                if filled is not None:
                    past = filled.reshape(K, N, T_h, P)[k]
                    values["rmse_re"] = M.bone_length_errors(past, reference, sk, bones=arm_bones)[0]
                    mask = np.broadcast_to(arm_cols, past.shape)
                    values["pos_rmse_re"] = M.masked_rmse(past, poses[:, :T_h], mask, sk.unit_cm)
            row.add(values)
            row.add_footsteps(steps, per_bone)
            errs.append(err)
            which.append(bone)
        div = M.diversity(gen, sk.unit_cm)
        row.per_seed["diversity"] = [div]
        errs, which = np.stack(errs), np.stack(which)  # (K, N, F)
        row.extra["sampler"] = {**run_as.to_dict(), "label": run_as.label}
        row.extra["worst_frames"] = _worst_list(errs, which, seeds, clip_indices, T_h, sk)
        worst[(setting.slug, condition)][src.label] = [
            (poses[n, T_h + f], gen[k, n, f], f"clip {clip_indices[n]}, seed {seeds[k, n]}, frame {T_h + f}: "
                                             f"{errs[k, n, f]:.0%} off")
            for k, n, f in M.worst_frames(errs, 4)]
        example = np.concatenate([poses[0, :T_h], gen[0, 0]], axis=0)
        if condition != "complete":
            example[:T_h] = filled[0] if filled is not None else contexts[c][0]  # reconstructed arm in green
        examples[(setting.slug, condition)][src.label] = example
        rows[condition] = row
    return rows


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
