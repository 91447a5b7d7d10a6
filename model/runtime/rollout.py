"""One request's autoregressive diffusion rollout as a state machine, and the batched tick.

A ``GenerationJob`` holds one request's state in normalized space (the last T_h poses, the controls
received so far, its own ``np.random.Generator``, its sampler plan, its roots and foot lock);
``tick(bundle, jobs)`` advances every job by one network call: one encoder call for the jobs that
start a step, one decoder call for every denoising job whatever its step. Windows, randomness,
streaming look-ahead, giving frames out and style: model/runtime/README.md ("How a request runs").
"""

from __future__ import annotations

import hashlib
from enum import Enum
from typing import NamedTuple

import numpy as np

from model.runtime.bundle import Bundle, Manifest
from model.runtime.footlock import FootLock, lock_config
from model.runtime.samplers import SamplerSpec
from model.runtime.style import StyleTrack, no_styles_error
from model.runtime.trajectory import RootTrack


class Phase(str, Enum):
    ENCODE = "encode"
    DENOISE = "denoise"
    STARVED = "starved"
    DONE = "done"


def seed_for(session_id: str) -> int:
    """The seed of a request without one: sha256 of the session id (UTF-8), first 8 bytes
    big-endian, mod 2**53 (docs/CONTRACTS.md), so any replica gives the same frames."""
    return int.from_bytes(hashlib.sha256(session_id.encode("utf-8")).digest()[:8], "big") % 2**53


def make_rng(seed: int | None = None, rng: np.random.Generator | None = None) -> np.random.Generator:
    """The request's generator: ``rng`` as given, else ``Generator(PCG64(seed))`` (seed required)."""
    if rng is not None:
        return rng
    if seed is None:
        raise ValueError("seed: either seed or rng is required")
    if not 0 <= int(seed) < 2**63:
        raise ValueError(f"seed: expected an integer in [0, 2^63), got {seed}")
    return np.random.Generator(np.random.PCG64(int(seed)))


class Output(NamedTuple):
    """Frames a job gave out: raw poses (n, P), after the foot lock where the job locks, and the
    root (X, Z, heading) of each, (n, 3) float32."""

    frames: np.ndarray
    roots: np.ndarray


class GenerationJob:
    """One request's autoregressive state (normalized space), driven by ``tick``.

    Input is validated where it enters (the service's request models, ``synthesis``,
    ``reconstruction``); the job only asserts the shapes its callers promise.

    Args:
        manifest: the bundle's manifest (window sizes, schedule, normalization, defaults).
        history_poses: raw poses (H, P), H >= 1; the last T_h are used (fewer: padded at the front
            as missing). NaN marks a missing value, fed to the encoder as 0 in normalized space
            (the mean pose). This is not what diffusion data dropout trained on (dropout feeds the
            forward-diffused context x_s), only the most neutral value.
        history_controls: raw controls (H, 3), one per history pose.
        controls: raw controls of the frames to generate (N, 3); may be empty when streaming.
        seed, rng: the request's randomness (``rng`` is used as is; else ``PCG64(seed)``).
        sampler: SamplerSpec (default: the manifest's).
        frames_per_step: frames committed per autoregressive step, 1..T_p (default: manifest's).
        frames: number of frames to generate when not streaming (default len(controls); extra
            frames repeat the last control).
        streaming: controls arrive with ``push_controls``; the job ends after ``close()``.
        lookahead: streaming only: future controls required beyond control j before a step at
            frame j starts (0..T_p-1; 0 = as soon as control j arrives; -1 = prefetch: once control
            j-1 is in, so that the step's frames are ready when their controls arrive).
        observed: optional normalized (N, P) values of the frames to generate, NaN where unknown:
            committed frames take these values where known (reconstruction).
        inpaint: with ``observed``, replace the known entries of the sample by their forward-
            diffused values before every network call (RePaint-style masked diffusion).
        keep_frames: keep the committed frames for ``frames`` / ``frames_n`` and the frames given
            out for ``output`` (default). A caller that takes each tick's frames as they come (the
            service) passes False, so that a stream of any length holds only the windows the
            model needs.
        style: a styled bundle's initial style name (default: the manifest's ``style.default``);
            it holds for the history frames too. ``StyleError`` for an unknown name or for any
            style on a bundle without styles. Changes: ``set_style``.
        step_phase: streaming only, 0..frames_per_step-1: the first step commits ``frames_per_step -
            step_phase`` frames, so the later steps start at frames ``frames_per_step - step_phase``
            (mod frames_per_step). Streams started together with different phases spread their
            steps over the frame periods instead of all stepping in the same one (the service
            takes the stream's seed modulo frames_per_step).
        foot_lock: pin planted heels of the frames given out (``model.runtime.footlock``): True
            with the manifest's thresholds (or the defaults), None the manifest's choice, False
            (default) none. The lock is primed with ``history_poses`` and ``history_controls`` as
            given (all of them, not only the last T_h), on the first frame it locks.

    Memory: the job holds the last T_h poses and the controls from frame ``frames_done - T_h``
    on (a buffer that grows by doubling and drops what no window needs when it fills), the
    frames committed and not yet given out (at most a step's) and the controls their roots still
    need, so a push costs O(k) amortized and a stream of hours holds as much as one of seconds.
    """

    def __init__(
        self,
        manifest: Manifest,
        history_poses: np.ndarray,
        history_controls: np.ndarray,
        controls: np.ndarray | None = None,
        *,
        seed: int | None = None,
        rng: np.random.Generator | None = None,
        sampler: SamplerSpec | None = None,
        frames_per_step: int | None = None,
        frames: int | None = None,
        streaming: bool = False,
        lookahead: int = 0,
        observed: np.ndarray | None = None,
        inpaint: bool = False,
        keep_frames: bool = True,
        style: str | None = None,
        foot_lock: bool | None = False,
        step_phase: int = 0,
    ) -> None:
        m = manifest
        self.manifest = m
        self.T_h, self.T_p, self.P = m.history_frames, m.horizon_frames, m.pose_dim
        self.C = m.control_dim
        self.schedule = m.schedule
        norm = m.normalization
        self.sampler = sampler if sampler is not None else m.default_sampler
        self.sampler_impl = self.sampler.build(self.schedule, m.prediction)  # validates the spec
        self.plan = self.sampler_impl.timesteps()  # (K,) decreasing
        self.plan_next = self.sampler_impl.next_steps()  # (K,)
        self.frames_per_step = int(frames_per_step if frames_per_step is not None else m.frames_per_step)
        assert 1 <= self.frames_per_step <= self.T_p, f"frames_per_step {self.frames_per_step} not in [1, {self.T_p}]"
        assert -1 <= int(lookahead) < self.T_p, f"lookahead {lookahead} not in [-1, {self.T_p - 1}]"
        assert lookahead >= 0 or streaming, "lookahead -1 (prefetch) is for streams"
        self.lookahead = int(lookahead)
        assert step_phase == 0 or (streaming and 0 <= step_phase < self.frames_per_step), f"step_phase {step_phase}"
        self._first_step_frames = self.frames_per_step - int(step_phase)
        if m.style is None and style is not None:
            raise no_styles_error(style)
        self.style_track = StyleTrack(m.style, style) if m.style is not None else None
        self.rng = make_rng(seed, rng)
        self.seed = seed

        hp = np.asarray(history_poses, dtype=np.float32)[-self.T_h:]
        hc = np.asarray(history_controls, dtype=np.float32)[-self.T_h:]
        assert hp.ndim == 2 and hp.shape[1] == self.P and hp.shape[0] >= 1, f"history poses {hp.shape}"
        assert hc.shape == (hp.shape[0], self.C), f"history controls {hc.shape} for poses {hp.shape}"
        pad = self.T_h - hp.shape[0]
        hist = np.nan_to_num(norm.normalize_pose(hp), nan=0.0)  # (<=T_h, P)
        hctl = norm.normalize_control(hc)
        if pad:  # too short a history: missing frames in front, their controls repeat the first
            hist = np.concatenate([np.zeros((pad, self.P), np.float32), hist])
            hctl = np.concatenate([np.repeat(hctl[:1], pad, axis=0), hctl])
        self._hist = hist.astype(np.float32)  # (T_h, P): poses of frames j-T_h .. j-1
        # Controls, numbered from the first history frame: number T_h + j is frame j's control.
        # The buffer's row r holds number self._c_first + r; rows past self._c_len are free.
        self._cbuf = np.empty((self.T_h + self.T_p, self.C), np.float32)
        self._c_first, self._c_len = 0, 0
        self.frames_done = 0
        self._append(hctl.astype(np.float32))
        if controls is not None and np.size(controls):
            self._append(norm.normalize_control(np.asarray(controls, np.float32).reshape(-1, self.C)))
        self.streaming = bool(streaming)
        self.closed = not self.streaming
        n_given = self.controls_received
        if self.streaming:
            self.total: int | None = None
        else:
            self.total = int(frames) if frames is not None else n_given
            assert self.total >= 0 and (self.total == 0 or n_given > 0), f"{self.total} frames from {n_given} controls"
        if observed is not None:
            observed = np.asarray(observed, np.float32)
            assert observed.ndim == 2 and observed.shape[1] == self.P, f"observed {observed.shape}"
        assert observed is not None or not inpaint, "inpaint requires observed values"
        self._observed = observed  # (N_obs, P) normalized, NaN = unknown
        self.inpaint = bool(inpaint)

        self._keep_frames = bool(keep_frames)
        self._frames_n: list[np.ndarray] = []  # committed normalized frames, each (P,), if kept
        # Giving out: committed raw frames wait in _ungiven until their roots are known.
        self.foot_lock = lock_config(m.foot_lock, foot_lock)  # the thresholds in force, None: no lock
        self._lock: FootLock | None = None  # primed on the first frame it locks
        self._lock_history = (np.array(history_poses), np.array(history_controls)) if self.foot_lock else None
        self._roots = RootTrack(hc[-1])
        if controls is not None and np.size(controls):
            self._roots.push(np.asarray(controls, np.float32).reshape(-1, self.C))
        self._ungiven: list[np.ndarray] = []  # raw frames (P,) committed, not given out yet
        self._given = 0  # frames given out
        self._outbox: list[Output] = []  # given out, not yet taken (``take_output``)
        self._kept: list[Output] = []  # everything given out, if keep_frames
        self._y: np.ndarray | None = None  # (T_p, P) current sample
        self._k = 0  # index into plan
        self.context: dict[str, np.ndarray] | None = None  # encoder outputs, each (1, ...)
        self._context_rows: tuple[dict[str, np.ndarray], int] | None = None  # (batch of contexts, this job's row)
        self._commit_n = 0
        self.phase = Phase.ENCODE
        self._update_ready()

    # ----- controls and lifecycle ---------------------------------------------------------
    def _append(self, c: np.ndarray) -> None:
        """Append normalized controls (k, C): amortized O(k), dropping rows no window needs."""
        k = c.shape[0]
        if self._c_len + k > self._cbuf.shape[0]:
            # The next window starts at number frames_done; keep the last row (it repeats).
            drop = max(0, min(self.frames_done - self._c_first, self._c_len - 1)) if self._c_len else 0
            live = self._cbuf[drop:self._c_len]
            buf = np.empty((max(2 * (live.shape[0] + k), self.T_h + self.T_p), self.C), np.float32)
            buf[:live.shape[0]] = live
            self._cbuf, self._c_first, self._c_len = buf, self._c_first + drop, live.shape[0]
        self._cbuf[self._c_len:self._c_len + k] = c
        self._c_len += k

    @property
    def controls_received(self) -> int:
        """Future controls known so far (frames that may be generated)."""
        return self._c_first + self._c_len - self.T_h

    def push_controls(self, controls: np.ndarray) -> None:
        """Streaming: append raw controls (k, C); a starved job becomes ready."""
        if not self.streaming or self.closed:
            raise RuntimeError("push_controls: not an open streaming job")
        c = np.asarray(controls, np.float32).reshape(-1, self.C)
        self._append(self.manifest.normalization.normalize_control(c))
        self._roots.push(c)
        self._give_out()
        self._update_ready()

    def close(self) -> None:
        """Streaming: no more controls; the job ends after the frames it has controls for (frames
        already committed past them, under the hold policy, are the caller's to drop)."""
        if not self.closed:
            self.closed = True
            self.total = self.controls_received
            self._give_out()
        self._update_ready()

    def set_style(self, name: str, at_frame: int | None = None) -> None:
        """Ramp to style ``name`` from generated frame ``at_frame`` on (default: the first
        frame whose step has not started), over the manifest's ``style.ramp_frames``, starting from the
        weights the track has there (a blend when it interrupts a ramp). Windows already encoded
        keep their styles. StyleError: unknown name, or a bundle without styles."""
        if self.style_track is None:
            raise no_styles_error(name)
        if at_frame is None:  # mid-step, the frames being denoised were encoded already
            at_frame = self.frames_done + (self._commit_n if self.phase is Phase.DENOISE else 0)
        self.style_track.set_style(name, at_frame)

    def _update_ready(self) -> None:
        """encode <-> starved <-> done transitions between autoregressive steps."""
        if self.phase not in (Phase.ENCODE, Phase.STARVED):
            return
        total = self.total
        if total is not None and self.frames_done >= total:
            self.phase = Phase.DONE
            return
        if not self.streaming:
            self.phase = Phase.ENCODE
            return
        avail = self.controls_received - self.frames_done
        if self.closed:
            need = 1
        elif self.lookahead < 0:  # prefetch, from the first control on
            need = 0 if self.controls_received > 0 else 1
        else:
            need = 1 + self.lookahead
        self.phase = Phase.ENCODE if avail >= need else Phase.STARVED

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    @property
    def runnable(self) -> bool:
        """True when the next tick has work for this job (encode or denoise)."""
        return self.phase is Phase.ENCODE or self.phase is Phase.DENOISE

    @property
    def has_output(self) -> bool:
        """True when frames were given out that ``take_output`` has not taken yet."""
        return bool(self._outbox)

    def take_output(self) -> Output | None:
        """The frames given out since the last call, with their roots; None when there are none."""
        if not self._outbox:
            return None
        out, self._outbox = self._outbox, []
        return out[0] if len(out) == 1 else Output(np.concatenate([o.frames for o in out]),
                                                   np.concatenate([o.roots for o in out]))

    @property
    def output(self) -> Output:
        """Every frame given out so far with its root (a job made with ``keep_frames``), up to
        ``total`` once it is known (a stream may have given out frames past its half-close before
        it came, as its caller drops them): once done, the ``total`` frames (locked, when the job
        locks) and their trajectory."""
        if not self._keep_frames:
            raise RuntimeError("output: this job was made with keep_frames=False")
        if not self._kept:
            return Output(np.empty((0, self.P), np.float32), np.empty((0, 3), np.float32))
        n = self.total
        return Output(np.concatenate([o.frames for o in self._kept])[:n], np.concatenate([o.roots for o in self._kept])[:n])

    def _give_out(self) -> None:
        """Give out the committed frames whose roots are known (all of them once the job is
        closed, the last control held past the end), locked when the job locks; a closed stream's
        frames past its last control are dropped."""
        if self.total is not None:
            del self._ungiven[max(self.total - self._given, 0):]
        n = len(self._ungiven) if self.closed else min(len(self._ungiven), self._roots.known)
        if n == 0:
            return
        frames, roots = np.stack(self._ungiven[:n]), self._roots.take(n, hold=self.closed)  # (n, P), (n, 3)
        del self._ungiven[:n]
        if self.foot_lock is not None:
            if self._lock is None:
                m, (hp, hc) = self.manifest, self._lock_history
                self._lock = FootLock.after_history(m.skeleton, m.fps, self.foot_lock, hp, hc, self.frames_per_step)
                self._lock_history = None
            frames = self._lock.apply(frames, roots)
        self._given += n
        out = Output(frames, roots)
        self._outbox.append(out)
        if self._keep_frames:
            self._kept.append(out)

    @property
    def frames_n(self) -> np.ndarray:
        """Committed frames in normalized space, (n, P) (a job made with ``keep_frames``): the
        network's, before the foot lock."""
        if not self._keep_frames:
            raise RuntimeError("frames: this job was made with keep_frames=False")
        return np.stack(self._frames_n) if self._frames_n else np.empty((0, self.P), np.float32)

    @property
    def frames(self) -> np.ndarray:
        """Committed frames in raw units, (n, P) (a job made with ``keep_frames``): the network's,
        before the foot lock; ``output`` has the frames given out."""
        return self.manifest.normalization.denormalize_pose(self.frames_n)

    # ----- the steps tick drives ----------------------------------------------------------
    def window(self) -> tuple[np.ndarray, np.ndarray]:
        """Encoder inputs for the next frame: motion (T_h, P), control (T_h + T_p, C), normalized."""
        j = self.frames_done
        lo = j - self._c_first  # buffer row of number j, the window's first control
        idx = np.minimum(np.arange(lo, lo + self.T_h + self.T_p), self._c_len - 1)  # repeat the last
        control = self._cbuf[idx]  # (T_h + T_p, C), a copy
        # An open stream holds its last control for the frames of the step it has none for yet.
        k = self.frames_per_step if j else self._first_step_frames
        remaining = k if self.total is None else self.total - j
        self._commit_n = max(1, min(k, remaining))
        return self._hist, control

    def style_window(self) -> np.ndarray | None:
        """The encoder's style input for the next frame: the weights (T_h + T_p, K) of the frames
        of ``window``'s controls, j-T_h .. j+T_p-1; None for a bundle without styles."""
        if self.style_track is None:
            return None
        j = self.frames_done
        self.style_track.forget_before(j - self.T_h)  # no later window reads an earlier frame
        return self.style_track.weights(np.arange(j - self.T_h, j + self.T_p))

    def start_step(self, context: dict[str, np.ndarray], rows: tuple[dict[str, np.ndarray], int] | None = None) -> None:
        """After encoding: keep the context rows (each (1, ...)) and draw y_S (T_p, P).

        ``rows``: (the encoder's whole batch output, this job's row in it), so that a decoder call
        over the same jobs in the same order can take that batch as it is (``_batch_context``).
        """
        self.context = context
        self._context_rows = rows
        self._y = self.rng.standard_normal((self.T_p, self.P), dtype=np.float32)
        self._k = 0
        self.phase = Phase.DENOISE

    @property
    def step(self) -> int:
        """Current diffusion step s of the plan (valid in denoise)."""
        return int(self.plan[self._k])

    @property
    def step_prev(self) -> int:
        return int(self.plan_next[self._k])

    def _known(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Observed values of the horizon frames j .. j+T_p-1: (values (T_p, P), mask (T_p, P))."""
        if self._observed is None:
            return None
        j = self.frames_done
        vals = np.full((self.T_p, self.P), np.nan, np.float32)
        seg = self._observed[j:j + self.T_p]
        vals[: seg.shape[0]] = seg
        mask = ~np.isnan(vals)
        return np.where(mask, vals, 0.0).astype(np.float32), mask

    def sample_for_network(self) -> np.ndarray:
        """y_s (T_p, P) to feed the decoder; for inpainting, known entries are replaced by
        sqrt(a_bar_s) x_obs + sqrt(1 - a_bar_s) n (n drawn here)."""
        if not self.inpaint:
            return self._y
        known = self._known()
        noise = self.rng.standard_normal((self.T_p, self.P), dtype=np.float32)
        vals, mask = known
        ab = float(self.schedule.alpha_bar(self.step))
        diffused = np.sqrt(ab) * vals + np.sqrt(1.0 - ab) * noise
        self._y = np.where(mask, diffused, self._y).astype(np.float32)
        return self._y

    def draw_z(self) -> np.ndarray:
        """Noise for the coming update: drawn only when the sampler needs it (zeros otherwise)."""
        if self.sampler_impl.needs_noise(self.step_prev):
            return self.rng.standard_normal((self.T_p, self.P), dtype=np.float32)
        return np.zeros((self.T_p, self.P), np.float32)

    def finish_step(self, y_prev: np.ndarray) -> np.ndarray | None:
        """Store the updated sample; after the last plan entry commit frames, give out those whose
        roots are known (``take_output``) and return the committed frames raw (before the lock)."""
        self._y = y_prev
        self._k += 1
        if self._k < len(self.plan):
            return None
        y0 = self._y  # (T_p, P)
        known = self._known()
        if known is not None:
            vals, mask = known
            y0 = np.where(mask, vals, y0).astype(np.float32)
        n = self._commit_n
        new = y0[:n]  # (n, P)
        if self._keep_frames:
            self._frames_n.extend(new)
        self._hist = np.concatenate([self._hist, new])[-self.T_h:]
        self.frames_done += n
        self.context = None
        self._context_rows = None
        self._y = None
        self.phase = Phase.ENCODE
        self._update_ready()
        raw = self.manifest.normalization.denormalize_pose(new)  # (n, P)
        self._ungiven.extend(raw)
        self._give_out()
        return raw


class TickResult(dict):
    """``{job: raw frames (n, P)}`` for the jobs that gave frames out in this tick (after the foot
    lock where a job locks; also those a ``push_controls`` gave out since the job's last tick),
    ``roots`` ``{job: (n, 3)}`` the root of each of those frames, plus counts: ``encoder_batch``
    (rows encoded), ``decoder_batch`` (rows denoised = diffusion steps executed),
    ``frames_committed`` (frames the network committed) and ``jobs_finished``."""

    def __init__(self) -> None:
        super().__init__()
        self.roots: dict[GenerationJob, np.ndarray] = {}
        self.encoder_batch = 0
        self.decoder_batch = 0
        self.frames_committed = 0
        self.jobs_finished = 0


def _batch_context(jobs: list[GenerationJob], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The decoder's context inputs for ``jobs``, in order: each (B, ...) with row i from ``jobs[i]``.

    A reverse diffusion makes S' decoder calls over one encoding, and under steady load the same
    jobs are denoised together call after call. The batch built for them (or the encoder's own
    batch output, when they were encoded together) is kept on each job with its row, and taken as
    it is when the jobs and their order are unchanged: no copy of every job's cross-attention K/V
    per call. Otherwise the rows are concatenated once and that batch is kept for the next call.
    """
    if len(jobs) == 1:
        return jobs[0].context
    held = jobs[0]._context_rows
    if held is not None:
        batch = held[0]
        if (batch[names[0]].shape[0] == len(jobs)
                and all(j._context_rows is not None and j._context_rows[0] is batch and j._context_rows[1] == i
                        for i, j in enumerate(jobs))):
            return batch
    batch = {n: np.concatenate([j.context[n] for j in jobs], axis=0) for n in names}
    for i, job in enumerate(jobs):
        job._context_rows = (batch, i)
    return batch


def tick(bundle: Bundle, jobs) -> TickResult:
    """Advance every job by one network call; returns the frames given out per job, with their roots.

    Jobs in ``encode`` are encoded together (one encoder call) and take their first denoising
    step in this tick; all jobs in ``denoise`` share one decoder call (rows at any steps), then one
    ``Sampler.step`` over the rows of each sampler kind. Jobs in ``starved`` or
    ``done`` make no call; every job passed gives out what it has (``GenerationJob.take_output``).
    All jobs must belong to ``bundle``.
    """
    result = TickResult()
    jobs = list(jobs)
    for job in jobs:
        if job.phase is Phase.STARVED:
            job._update_ready()

    enc = [j for j in jobs if j.phase is Phase.ENCODE]
    if enc:
        windows = [j.window() for j in enc]
        motion = np.stack([w[0] for w in windows])  # (B, T_h, P)
        control = np.stack([w[1] for w in windows])  # (B, T_h + T_p, 3)
        styles = [j.style_window() for j in enc]
        if styles[0] is None:  # a bundle without styles: the encoder call as it always was
            ctx = bundle.encode(motion, control)
        else:
            ctx = bundle.encode(motion, control, style=np.stack(styles))  # (B, T_h + T_p, K)
        batch = {n: ctx[n] for n in bundle.context_inputs}
        for i, job in enumerate(enc):
            job.start_step({n: v[i:i + 1] for n, v in ctx.items()}, (batch, i))
        result.encoder_batch = len(enc)

    den = [j for j in jobs if j.phase is Phase.DENOISE]
    if den:
        _denoise(bundle, den, result)
    for job in jobs:
        out = job.take_output()
        if out is not None:
            result[job], result.roots[job] = out
    return result


def _denoise(bundle: Bundle, den: list[GenerationJob], result: TickResult) -> None:
    """One decoder call over the denoising jobs, then one vectorized update per sampler kind."""
    y = np.stack([j.sample_for_network() for j in den])  # (B, T_p, P)
    s = np.array([j.step for j in den], dtype=np.int64)  # (B,)
    s_prev = np.array([j.step_prev for j in den], dtype=np.int64)  # (B,)
    out = bundle.denoise(y, s, _batch_context(den, bundle.context_inputs))
    y_prev = np.empty_like(y)
    kinds: dict[type, list[int]] = {}
    for i, job in enumerate(den):  # one vectorized update per sampler kind
        kinds.setdefault(type(job.sampler_impl), []).append(i)
    for rows in kinds.values():
        r = np.asarray(rows)
        sampler = den[rows[0]].sampler_impl
        z = np.stack([den[i].draw_z() for i in rows]) if sampler.stochastic else None  # (b, T_p, P)
        y_prev[r] = sampler.step(y[r], out[r], s[r], s_prev[r], z)
    result.decoder_batch = len(den)
    for i, job in enumerate(den):
        committed = job.finish_step(y_prev[i])
        if committed is not None:
            result.frames_committed += committed.shape[0]
            result.jobs_finished += job.done


def run_to_completion(bundle: Bundle, jobs) -> None:
    """Tick until no job can progress (all done, or starved streams)."""
    jobs = list(jobs)
    while True:
        active = [j for j in jobs if j.phase in (Phase.ENCODE, Phase.DENOISE)]
        if not active:
            return
        tick(bundle, active)
