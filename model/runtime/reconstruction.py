"""Fill missing joints and frames of a motion with a bundle (paper section III-E), torch-free.

A joint is missing in a frame when any of its three values is NaN (API.md); a missing joint is
regenerated as a whole and marked in ``filled``; every observed joint is returned bit for bit.
``RECONSTRUCTION_METHODS``: ``"paper"`` (the paper's forward-then-backward procedure), ``"inpaint"`` (masked
diffusion) and ``"naive"`` (linear interpolation); each is described in model/runtime/README.md
("Reconstruction"). ``reconstruct_many`` batches the network calls of several requests.
"""

from __future__ import annotations

from typing import Iterator, NamedTuple

import numpy as np

from model.runtime.bundle import Bundle
from model.runtime.rollout import GenerationJob, make_rng, tick
from model.runtime.samplers import SamplerSpec, as_sampler
from model.runtime.trajectory import step_back

MODEL_METHODS = ("paper", "inpaint")  # the methods that run the model (the service offers these)
RECONSTRUCTION_METHODS = MODEL_METHODS + ("naive",)  # every method ``reconstruct`` takes (the CLI's)


class Reconstruction(NamedTuple):
    poses: np.ndarray  # (F, P) raw poses, observed joints unchanged
    filled: np.ndarray  # (F, J) bool, True where a joint was missing and has been filled


def missing_joints(poses: np.ndarray) -> np.ndarray:
    """(F, 3J) with NaN -> (F, J) bool: a joint is missing when any of its values is NaN."""
    p = np.asarray(poses)
    return np.isnan(p.reshape(p.shape[0], -1, 3)).any(axis=-1)


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[idx] with NaN rows where idx falls outside a."""
    out = np.full((len(idx), a.shape[1]), np.nan, np.float32)
    ok = (idx >= 0) & (idx < a.shape[0])
    out[ok] = a[idx[ok]]
    return out


def _ctrl(c: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Controls at frame indices, clamped to the motion (beyond the ends the end control repeats)."""
    return c[np.clip(idx, 0, c.shape[0] - 1)]


def _step_controls_back(c: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Reversed-time controls of original frames ``frames``: the step from frame i back to i-1."""
    return step_back(_ctrl(c, frames - 1)).astype(np.float32)  # control of frame i-1 moves i-1 -> i


def _fill(cur: np.ndarray, idx: np.ndarray, values: np.ndarray) -> None:
    """cur[idx] = values where cur is NaN (idx inside cur)."""
    ok = (idx >= 0) & (idx < cur.shape[0])
    rows = cur[idx[ok]]
    cur[idx[ok]] = np.where(np.isnan(rows), values[ok], rows)


class ReconstructionTask:
    """One reconstruction request as rounds of ``GenerationJob``s over the working copy ``cur``.

    Tick every job of ``jobs`` until done, then ``advance()``; after the last round ``finished``
    is True and ``result()`` the answer. ``poses`` must be prepared (``_prepare``): whole joints NaN.
    ``style``: a styled bundle's style for every job of every round (None: the manifest's default).
    """

    def __init__(self, bundle: Bundle, poses: np.ndarray, controls: np.ndarray, method: str,
                 rng: np.random.Generator, sampler: SamplerSpec | None, frames_per_step: int | None,
                 style: str | None = None) -> None:
        self.bundle, self.m, self.style = bundle, bundle.manifest, style
        self.cur = poses  # (F, P) raw, NaN = missing (whole joints)
        self.missing = missing_joints(poses)  # (F, J) what the result marks as filled
        self.ctrl = controls  # (F, 3) raw
        self.rng, self.sampler, self.fps = rng, sampler, frames_per_step
        self._rounds = self._paper() if method == "paper" else self._inpaint()
        self.jobs: list[GenerationJob] = []
        self.finished = False
        self.advance()

    def advance(self) -> None:
        try:
            self.jobs = next(self._rounds)
        except StopIteration:
            self.jobs, self.finished = [], True

    def result(self) -> Reconstruction:
        """The filled motion (F, P) (observed joints as given) and the mask of what was filled."""
        return Reconstruction(self.cur.astype(np.float32), self.missing)

    def _job(self, hist_poses, hist_ctrl, controls, observed, inpaint=False) -> GenerationJob:
        norm = self.m.normalization
        return GenerationJob(
            self.m, hist_poses, hist_ctrl, controls, rng=self.rng, sampler=self.sampler,
            frames_per_step=self.fps, observed=norm.normalize_pose(observed), inpaint=inpaint, style=self.style,
        )

    @staticmethod
    def _result(job: GenerationJob, observed: np.ndarray) -> np.ndarray:
        """The job's frames (n, P) raw, with the observed values exactly as given."""
        return np.where(np.isnan(observed), job.frames, observed).astype(np.float32)

    def _paper(self) -> Iterator[list[GenerationJob]]:
        T_h, F, cur, c = self.m.history_frames, self.cur.shape[0], self.cur, self.ctrl
        while True:
            holes = np.flatnonzero(np.isnan(cur).any(axis=1))
            if holes.size == 0:
                return
            A = int(holes[0])
            last_seen = int(np.flatnonzero(~np.isnan(cur).all(axis=1))[-1])
            if A > last_seen:
                # Only frames after the last observation remain: nothing comes after them to
                # reverse from, so they are the forward continuation of the complete frames.
                hist = np.arange(A - T_h, A)
                fut = np.arange(A, min(A + T_h, F))
                fwd = self._job(_rows(cur, hist), _ctrl(c, hist), _ctrl(c, fut), _rows(cur, fut))
                yield [fwd]
                _fill(cur, fut, fwd.frames)
                continue
            t = min(max(0, A - T_h // 2) + T_h - 1, F - 1)  # last frame of the history window
            hist = np.arange(t - T_h + 1, t + 1)  # (T_h,) may start below 0 for short motions
            fut = np.arange(t + 1, t + T_h + 1)  # (T_h,)
            obs_fut = _rows(cur, fut)
            fwd = self._job(_rows(cur, hist), _ctrl(c, hist), _ctrl(c, fut), obs_fut)
            yield [fwd]
            ahead = self._result(fwd, obs_fut)  # (T_h, P) frames t+1 .. t+T_h
            # Frames after the last observation have no future to come back from: the forward
            # pass is all there is to know about them, so it fills them directly.
            trailing = fut[fut > last_seen]
            _fill(cur, trailing, ahead[trailing - fut[0]])
            # Reversed time: history = frames t+T_h .. t+1, then generate frames t, t-1, .., A.
            rev_hist = fut[::-1]
            back = np.arange(t, A - 1, -1)  # (t - A + 1,)
            obs_back = _rows(cur, back)
            bwd = self._job(ahead[::-1], _step_controls_back(c, rev_hist), _step_controls_back(c, back), obs_back)
            yield [bwd]
            _fill(cur, back, self._result(bwd, obs_back))

    def _inpaint(self) -> Iterator[list[GenerationJob]]:
        T_h, F, cur, c = self.m.history_frames, self.cur.shape[0], self.cur, self.ctrl
        first = np.arange(0, T_h)
        if F > T_h:
            fut = np.arange(T_h, F)
            obs = _rows(cur, fut)
            job = self._job(_rows(cur, first), _ctrl(c, first), _ctrl(c, fut), obs, inpaint=True)
            yield [job]
            _fill(cur, fut, self._result(job, obs))
        back = np.arange(min(T_h, F) - 1, -1, -1)  # frames T_h-1 .. 0
        if not np.isnan(cur[back]).any():
            return
        rev_hist = np.arange(2 * T_h - 1, T_h - 1, -1)  # frames 2T_h-1 .. T_h (NaN beyond F)
        obs = _rows(cur, back)
        job = self._job(_rows(cur, rev_hist), _step_controls_back(c, rev_hist), _step_controls_back(c, back),
                        obs, inpaint=True)
        yield [job]
        _fill(cur, back, self._result(job, obs))


def _prepare(m, poses: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Float32 copies and the missing mask; the caller validated the motion (service, CLI)."""
    p = np.array(poses, dtype=np.float32)
    c = np.asarray(controls, dtype=np.float32)
    assert p.ndim == 2 and p.shape[1] == m.pose_dim and c.shape == (len(p), m.control_dim), (p.shape, c.shape)
    missing = missing_joints(p)  # (F, J)
    assert not missing.all(), "nothing is observed"
    p.reshape(p.shape[0], -1, 3)[missing] = np.nan  # a joint with any NaN is missing as a whole
    return p, c, missing


def naive_fill(poses: np.ndarray, mean_pose: np.ndarray) -> np.ndarray:
    """Baseline: per value, linear interpolation in time between observations (held constant
    outside them); ``mean_pose`` (P,) where a value is never observed. (F, P) -> (F, P)."""
    p = np.array(poses, dtype=np.float64)
    t = np.arange(p.shape[0])
    for col in range(p.shape[1]):
        ok = ~np.isnan(p[:, col])
        if not ok.any():
            p[:, col] = mean_pose[col]
        elif not ok.all():
            p[~ok, col] = np.interp(t[~ok], t[ok], p[ok, col])
    return p.astype(np.float32)


def reconstruct_many(
    bundle: Bundle,
    poses: list[np.ndarray],
    controls: list[np.ndarray],
    method: str = "paper",
    seeds: list[int] | None = None,
    rngs: list[np.random.Generator] | None = None,
    sampler: SamplerSpec | dict | None = None,
    frames_per_step: int | None = None,
    styles: list[str | None] | None = None,
) -> list[Reconstruction]:
    """``reconstruct`` for several motions; their job rounds share encoder and decoder calls.
    ``styles``: a styled bundle's style per motion (a name or None: the default)."""
    if method not in RECONSTRUCTION_METHODS:
        raise ValueError(f"method: expected one of {list(RECONSTRUCTION_METHODS)}, got {method!r}")
    m = bundle.manifest
    n = len(poses)
    if len(controls) != n:
        raise ValueError(f"controls: expected {n} motions, got {len(controls)}")
    sampler = as_sampler(sampler)
    if sampler is not None:
        sampler.validate(m.schedule)
    checked = [_prepare(m, p, c) for p, c in zip(poses, controls)]
    if method == "naive":
        mean = m.normalization.pose_mean
        return [Reconstruction(np.where(np.isnan(p), naive_fill(p, mean), p).astype(np.float32), miss)
                for p, _, miss in checked]
    if rngs is None:
        if seeds is None:
            raise ValueError("seed: either seeds or rngs is required")
        rngs = [make_rng(s) for s in seeds]
    styles = list(styles) if styles is not None else [None] * n
    if len(styles) != n:
        raise ValueError(f"styles: expected {n} (one per motion), got {len(styles)}")
    tasks = [ReconstructionTask(bundle, p, c, method, r, sampler, frames_per_step, style=st)
             for (p, c, _), r, st in zip(checked, rngs, styles)]
    while True:
        active = [t for t in tasks if not t.finished]
        if not active:
            break
        tick(bundle, [j for t in active for j in t.jobs if not j.done])
        for t in active:
            if all(j.done for j in t.jobs):
                t.advance()
    return [t.result() for t in tasks]


def reconstruct(
    bundle: Bundle,
    poses: np.ndarray,
    controls: np.ndarray,
    method: str = "paper",
    seed: int | None = None,
    rng: np.random.Generator | None = None,
    sampler: SamplerSpec | dict | None = None,
    frames_per_step: int | None = None,
) -> Reconstruction:
    """Fill the missing joints and frames of one motion.

    Args:
        bundle: a loaded bundle.
        poses: raw poses (F, P), finite or NaN where missing (a joint with any NaN is missing as a
            whole), at least one joint observed.
        controls: raw controls (F, 3), finite.
        method: "paper" (III-E, default), "inpaint" (masked diffusion) or "naive" (baseline).
        seed, rng: the request's randomness (one is required except for "naive").
        sampler: SamplerSpec or {"name", "steps"} (default: the bundle's).
        frames_per_step: frames kept per denoising loop (default: the bundle's).
    Returns:
        Reconstruction(poses (F, P) with observed joints unchanged, filled (F, J) bool).
    Raises:
        ValueError for an unknown method or neither seed nor rng; the motion itself is checked by
        the caller (the service's request models, the CLI).
    """
    rngs = None if rng is None else [rng]
    seeds = None if seed is None else [seed]
    return reconstruct_many(bundle, [poses], [controls], method, seeds, rngs, sampler, frames_per_step)[0]
