"""Motion synthesis from a bundle: ``generate`` (one request), ``generate_many`` (a batch) and
``stream_many`` (a batch of joystick streams, one control per frame).

All drive ``GenerationJob`` with ``tick``, as the service's engine does, so a request gives the
same frames here, batched here, or in the service: the job gives out the frames with their
trajectory and, when asked, pins planted heels (``foot_lock``, the job's own stage).

A styled bundle takes a style per request (default: its manifest's) and style changes
``[(frame, name), ...]`` that ramp (``model.runtime.style``); ``StyleError`` (a ValueError) for an
unknown name or for a style on a bundle without styles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.runtime.bundle import Bundle
from model.runtime.rollout import GenerationJob, make_rng, run_to_completion
from model.runtime.samplers import SamplerSpec, as_sampler


@dataclass(frozen=True)
class GenerationResult:
    frames: np.ndarray  # (N, P) generated poses, raw units, local frame
    trajectory: np.ndarray  # (N, 3) root (X, Z, heading) at each generated frame
    seed: int | None
    sampler: SamplerSpec
    frames_per_step: int


def _job(bundle: Bundle, history_poses, history_controls, controls, seed, rng, sampler, frames_per_step, frames,
         foot_lock, style=None, style_changes=(), **stream):
    m = bundle.manifest
    shape = np.shape(history_poses)  # the poses go to the job as given: it primes the foot lock with them
    assert len(shape) == 2 and shape[0] >= m.history_frames, f"history {shape}"  # validated by the caller
    assert np.shape(history_controls) == (shape[0], m.control_dim), f"history controls {np.shape(history_controls)}"
    assert np.isfinite(history_controls).all() and np.isfinite(controls).all(), "controls must be finite"
    job = GenerationJob(
        m, history_poses, history_controls, controls, seed=seed, rng=rng, sampler=sampler,
        frames_per_step=frames_per_step, frames=frames, style=style, foot_lock=foot_lock, **stream,
    )
    for frame, name in sorted(style_changes or (), key=lambda c: c[0]):  # stable: same-frame changes keep their order
        job.set_style(name, frame)
    return job


def _result(job: GenerationJob, seed) -> GenerationResult:
    frames, trajectory = job.output  # the job's ``total`` frames (a stream drops those past its close)
    return GenerationResult(frames, trajectory, seed, job.sampler, job.frames_per_step)


def generate_many(
    bundle: Bundle,
    histories: list[np.ndarray],
    history_controls: list[np.ndarray],
    controls: list[np.ndarray],
    seeds: list[int] | None = None,
    rngs: list[np.random.Generator] | None = None,
    sampler: SamplerSpec | dict | None = None,
    frames_per_step: int | None = None,
    frames: int | None = None,
    foot_lock: bool | None = None,
    styles: list[str | None] | None = None,
    style_changes: list | None = None,
) -> list[GenerationResult]:
    """``generate`` for several requests, batched (one encoder / decoder call per tick for all).

    Args are lists with one entry per request (see ``generate``); ``seeds`` or ``rngs`` is
    required; ``sampler``, ``frames_per_step``, ``frames`` and ``foot_lock`` apply to every request.
    ``styles`` (a name or None per request) and ``style_changes`` (a list of (frame, name) per
    request) only for a styled bundle.
    """
    n = len(histories)
    if len(history_controls) != n or len(controls) != n:
        raise ValueError(f"generate_many: {n} histories but {len(history_controls)} history controls "
                         f"and {len(controls)} control sequences")
    if rngs is None:
        if seeds is None:
            raise ValueError("seed: either seeds or rngs is required")
        if len(seeds) != n:
            raise ValueError(f"seeds: expected {n}, got {len(seeds)}")
        rngs = [make_rng(s) for s in seeds]
    seeds = list(seeds) if seeds is not None else [None] * n
    styles = list(styles) if styles is not None else [None] * n
    style_changes = list(style_changes) if style_changes is not None else [()] * n
    if len(styles) != n or len(style_changes) != n:
        raise ValueError(f"generate_many: {n} requests but {len(styles)} styles and {len(style_changes)} style changes")
    sampler = as_sampler(sampler)
    jobs = [_job(bundle, h, hc, c, s, r, sampler, frames_per_step, frames, foot_lock, st, sc)
            for h, hc, c, s, r, st, sc in zip(histories, history_controls, controls, seeds, rngs, styles, style_changes)]
    run_to_completion(bundle, jobs)
    return [_result(j, s) for j, s in zip(jobs, seeds)]


def stream_many(
    bundle: Bundle,
    histories: list[np.ndarray],
    history_controls: list[np.ndarray],
    controls: list[np.ndarray],
    seeds: list[int],
    sampler: SamplerSpec | dict | None = None,
    frames_per_step: int | None = None,
    lookahead: int = 0,
    foot_lock: bool | None = None,
    styles: list[str | None] | None = None,
) -> list[GenerationResult]:
    """What N joystick clients of ``StreamGenerate`` get, each sending one control per frame in lockstep.

    Every request is a streaming ``GenerationJob`` (its seed, ``sampler``, ``frames_per_step``
    and ``lookahead``, as the service makes it) that learns its controls one at a time: for frame
    i = 0 .. F-1 control i is pushed to every stream that has one, then all jobs run until each
    is starved (``run_to_completion``; one encoder / decoder call per tick for all of them, as
    the service's batcher batches its streams); after the last control every stream is closed
    and run out. So each step is encoded from the controls received so far: under the hold
    policy (``model.runtime.rollout``) an open stream commits ``frames_per_step`` frames as soon
    as the step's first control is in, generating the frames whose control has not arrived with
    the last received control held, and pads the window's look-ahead controls with the last
    received one. ``generate_many``, by contrast, knows every future control.

    Args are lists with one entry per request, as for ``generate_many`` (controls (F, 3), the
    stream's controls in order; seeds required). ``frames_per_step``: frames a step commits
    (default: the manifest's; the service streams at its ``stream_frames_per_step``, 4 unless
    configured). ``lookahead``: controls beyond control j a stream awaits before generating
    frame j (the API's ``lookahead``, 0 = as soon as control j arrives; -1 = the service's default
    prefetch, ``stream_prefetch``: a step starts once the control before it is in).
    ``foot_lock``: as for ``generate`` (the lock is causal: the job locks each frame as it gives it out).
    ``styles``: a styled bundle's style per stream (a name or None: the default), as a stream's start names it.
    Returns:
        one ``GenerationResult`` per request: its first F committed frames (a stream drops the
        frames committed past its half-close) and the trajectory of its F controls.
    """
    n = len(histories)
    if len(history_controls) != n or len(controls) != n:
        raise ValueError(f"stream_many: {n} histories but {len(history_controls)} history controls "
                         f"and {len(controls)} control sequences")
    if seeds is None or len(seeds) != n:
        raise ValueError(f"seeds: expected {n}, got {None if seeds is None else len(seeds)}")
    m = bundle.manifest
    controls = [np.asarray(c, np.float32).reshape(-1, m.control_dim) for c in controls]
    if not all(np.isfinite(c).all() for c in controls):
        raise ValueError("controls must be finite")
    sampler = as_sampler(sampler)
    styles = list(styles) if styles is not None else [None] * n
    if len(styles) != n:
        raise ValueError(f"stream_many: {n} requests but {len(styles)} styles")
    jobs = [_job(bundle, h, hc, np.empty((0, m.control_dim), np.float32), s, None, sampler, frames_per_step, None,
                 foot_lock, st, (), streaming=True, lookahead=lookahead, keep_frames=True)
            for h, hc, s, st in zip(histories, history_controls, seeds, styles)]
    for i in range(max((len(c) for c in controls), default=0)):
        for job, c in zip(jobs, controls):
            if i < len(c) and job.controls_received == i:  # this stream has not got control i yet
                job.push_controls(c[i:i + 1])
        run_to_completion(bundle, jobs)  # starved streams are skipped
    for job in jobs:
        job.close()
    run_to_completion(bundle, jobs)
    return [_result(j, s) for j, s in zip(jobs, seeds)]


def generate(
    bundle: Bundle,
    history_poses: np.ndarray,
    history_controls: np.ndarray,
    controls: np.ndarray,
    seed: int | None = None,
    rng: np.random.Generator | None = None,
    sampler: SamplerSpec | dict | None = None,
    frames_per_step: int | None = None,
    frames: int | None = None,
    foot_lock: bool | None = None,
    style: str | None = None,
    style_changes=(),
) -> GenerationResult:
    """Synthesize frames that follow a history under controls.

    Args:
        bundle: a loaded bundle.
        history_poses: raw finite poses (H, P), H >= T_h; only the last T_h frames are used.
        history_controls: raw controls (H, 3), one per history pose.
        controls: raw controls (N, 3), control i for generated frame i.
        seed, rng: randomness (``rng`` wins; one of them is required).
        sampler: SamplerSpec or {"name", "steps"} (default: the bundle's).
        frames_per_step: frames kept per denoising loop, 1..T_p (default: the bundle's).
        frames: frames to generate (default N; frames beyond N repeat the last control).
        foot_lock: pin planted heels (``model.runtime.footlock``); None: the bundle's choice.
        style: a styled bundle's style from the first frame (and for the history); None: the
            manifest's default.
        style_changes: [(frame, name), ...]: from generated frame ``frame`` on, ramp to ``name``
            over the manifest's ``style.ramp_frames`` (``GenerationJob.set_style``).
    Returns:
        GenerationResult with frames (N, P) and trajectory (N, 3).
    Raises:
        StyleError: an unknown style name, or a style for a bundle without styles.
    """
    return generate_many(
        bundle, [history_poses], [history_controls], [controls],
        seeds=None if seed is None else [seed], rngs=None if rng is None else [rng],
        sampler=sampler, frames_per_step=frames_per_step, frames=frames, foot_lock=foot_lock,
        styles=[style], style_changes=[style_changes],
    )[0]
