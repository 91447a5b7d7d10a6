"""The planted-foot lock (model.runtime.footlock): pins a sliding planted heel, keeps the leg's bones,
touches nothing else, lets go when the heel lifts or slides away, and is causal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.dataset import load_prepared
from model.runtime.bundle import Manifest, load_bundle, shipped_bundle
from model.runtime.footlock import FootLock, FootLockConfig, lock_config
from model.runtime.rollout import GenerationJob, tick
from model.runtime.samplers import SamplerSpec
from model.runtime.trajectory import generation_trajectory, to_world

ROOT = Path(__file__).resolve().parents[3]
DATA = ROOT / "data" / "prepared" / "humanoid3d.npz"
T_H = 10


@pytest.fixture(scope="module")
def standing():
    """A recorded humanoid3d frame standing on both heels (below 3 cm, under the body), and its skeleton."""
    data = load_prepared(DATA)
    sk = data.skeleton
    poses = data.clips[..., : sk.pose_dim].reshape(-1, sk.num_joints, 3)
    heels = poses[:, list(sk.heels)]
    stride = np.abs(heels[:, 0, 2] - heels[:, 1, 2])  # forward distance between the heels
    low = heels[:, :, 1].max(axis=1) < 0.03
    pose = poses[np.flatnonzero(low)[np.argmin(stride[low])]].reshape(-1)
    assert pose.reshape(-1, 3)[list(sk.heels), 1].max() < 0.03
    return pose.astype(np.float32), sk, float(data.fps)


def _glide(pose, frames: int, speed_m: float):
    """One still pose carried forward by the root at ``speed_m`` metres a frame: both heels skate."""
    history = np.repeat(pose[None], T_H, axis=0)
    controls = np.tile(np.array([0.0, speed_m, 0.0], np.float32), (T_H + frames, 1))
    traj = generation_trajectory(controls[T_H - 1], controls[T_H:])
    return history, controls[:T_H], np.repeat(pose[None], frames, axis=0), traj


def _heels(world, sk):
    return world.reshape(len(world), -1, 3)[:, list(sk.heels)]


def _leg_lengths(frames, sk):
    j = frames.reshape(len(frames), -1, 3)
    out = []
    for heel in sk.heels:
        knee = sk.parents[heel]
        hip = sk.parents[knee]
        out.append(np.linalg.norm(j[:, knee] - j[:, hip], axis=-1))
        out.append(np.linalg.norm(j[:, heel] - j[:, knee], axis=-1))
    return np.stack(out, axis=1)


def test_a_skating_planted_heel_is_pinned_with_the_legs_bones_kept(standing):
    pose, sk, fps = standing
    cfg = FootLockConfig(slide_fraction=0.0)  # held still
    speed = 0.005  # 10 cm/s at 20 fps: below the touch-down speed, a planted heel that slides
    hist, hctl, frames, traj = _glide(pose, 40, speed)
    lock = FootLock.after_history(sk, fps, cfg, hist, hctl)
    out = lock.apply(frames, traj)
    raw_heels, heels = _heels(to_world(frames, traj), sk), _heels(to_world(out, traj), sk)
    assert np.abs(np.diff(raw_heels[..., [0, 2]], axis=0)).max() > 0.004  # the input skates
    # Pinned during the history already (a still, low heel): held until it has slid slide_off_cm.
    held = int(cfg.slide_off_cm / 100 / speed) - T_H
    assert held > 5
    np.testing.assert_allclose(heels[:held], np.broadcast_to(heels[:1], heels[:held].shape), atol=1e-6)
    # Thigh and shin keep their generated lengths on every frame; nothing but knees and heels moves.
    np.testing.assert_allclose(_leg_lengths(out, sk), _leg_lengths(frames, sk), atol=1e-6)
    legs = {j for heel in sk.heels for j in (heel, sk.parents[heel])}
    other = [j for j in range(sk.num_joints) if j not in legs]
    np.testing.assert_array_equal(out.reshape(40, -1, 3)[:, other], frames.reshape(40, -1, 3)[:, other])
    assert not np.allclose(out, frames)


@pytest.mark.parametrize("fraction", [0.2, 0.5])
def test_a_planted_heel_keeps_only_its_slide_fraction_of_the_generated_slide(standing, fraction):
    """The default: a pinned heel moves by slide_fraction of each generated step (10 cm/s in, 2 cm/s
    out at 0.2), the gap to the generated heel growing at the rest until it reaches the leash."""
    pose, sk, fps = standing
    cfg = FootLockConfig(slide_fraction=fraction)
    speed = 0.005  # 10 cm/s a frame at 20 fps
    hist, hctl, frames, traj = _glide(pose, 60, speed)
    out = FootLock.after_history(sk, fps, cfg, hist, hctl).apply(frames, traj)
    raw_heels, heels = _heels(to_world(frames, traj), sk), _heels(to_world(out, traj), sk)
    moved = np.linalg.norm(np.diff(heels[..., [0, 2]], axis=0), axis=-1) * 100 * fps  # cm/s
    gap = np.linalg.norm((heels - raw_heels)[..., [0, 2]], axis=-1) * 100
    on_leash = int(np.argmax(gap.min(axis=1) > cfg.slide_off_cm - 1e-4))
    # the history's frames slid too: the leash is reached slide_off / ((1 - f) speed) frames after
    # the touch-down (the history's first frame), less the T_H frames of history
    assert abs(on_leash - (cfg.slide_off_cm / 100 / ((1 - fraction) * speed) - T_H)) <= 1.5
    np.testing.assert_allclose(moved[: on_leash - 1], fraction * speed * 100 * fps, rtol=1e-3)
    np.testing.assert_allclose(moved[on_leash + 1:], speed * 100 * fps, rtol=1e-3)  # then dragged
    assert gap.max() <= cfg.slide_off_cm + 1e-4
    np.testing.assert_allclose(_leg_lengths(out, sk), _leg_lengths(frames, sk), atol=1e-6)


def test_the_pin_steps_over_the_jumps_at_the_seams_between_generation_steps(standing):
    """With 4 frames a step the generated heel jumps where a step begins (frames 0, 4, 8, ...): the
    pin keeps its fraction of the slide within the steps and carries it over the seams; told that
    every frame is a step (k = 1), the same frames move it by its fraction of each jump too."""
    pose, sk, fps = standing
    cfg = FootLockConfig(slide_fraction=0.2, slide_off_cm=50.0)  # a long leash: only the fraction moves the pin
    speed, jump, n = 0.001, 0.01, 24  # 2 cm/s of slide, 1 cm more into every step's first frame
    hist, hctl, frames, traj = _glide(pose, n, speed)
    seams = np.arange(n) // 4 + 1  # seams passed by frame j (frame 0 is one: the history's end)
    frames = frames.reshape(n, -1, 3).copy()
    frames[..., 2] += jump * seams[:, None]  # the whole body, forward (local z; heading 0)
    frames = frames.reshape(n, -1)
    raw = _heels(to_world(frames, traj), sk)
    raw_step = np.linalg.norm(np.diff(raw[..., [0, 2]], axis=0), axis=-1)  # (n - 1, H): into frame j + 1
    into_seam = (np.arange(1, n) % 4 == 0)
    assert raw_step[into_seam].min() > 5 * raw_step[~into_seam].max()  # the input jumps at the seams
    for k, expect_jumps in ((4, False), (1, True)):
        out = FootLock.after_history(sk, fps, cfg, hist, hctl, frames_per_step=k).apply(frames, traj)
        moved = np.linalg.norm(np.diff(_heels(to_world(out, traj), sk)[..., [0, 2]], axis=0), axis=-1)
        np.testing.assert_allclose(moved[~into_seam], 0.2 * raw_step[~into_seam], rtol=1e-3)
        np.testing.assert_allclose(moved[into_seam], 0.2 * (raw_step[into_seam] if expect_jumps else speed),
                                   rtol=1e-3)


def test_a_heel_that_keeps_sliding_is_led_on_a_leash_then_let_go_when_it_lifts(standing):
    pose, sk, fps = standing
    cfg = FootLockConfig(slide_fraction=0.0)
    speed = 0.005
    hist, hctl, frames, traj = _glide(pose, 60, speed)
    lift = np.clip(np.arange(60) - 39, 0, None) * 0.01  # from frame 40 the body rises 1 cm a frame
    frames = frames.reshape(60, -1, 3).copy()
    frames[..., 1] += lift[:, None]
    frames = frames.reshape(60, -1)
    out = FootLock.after_history(sk, fps, cfg, hist, hctl).apply(frames, traj)
    raw_heels, heels = _heels(to_world(frames, traj), sk), _heels(to_world(out, traj), sk)
    gap = np.linalg.norm((heels - raw_heels)[..., [0, 2]], axis=-1) * 100  # cm behind the generated heel
    assert gap[:40].max() <= cfg.slide_off_cm + 1e-4  # never further behind than the leash
    assert gap[35:40].min() > cfg.slide_off_cm - 1e-4  # on the leash: dragged at the generated speed
    dragged = np.linalg.norm(np.diff(heels[30:40, :, [0, 2]], axis=0), axis=-1) * 100 * fps
    np.testing.assert_allclose(dragged, speed * 100 * fps, rtol=1e-3)
    # lifted 2 cm (frame 41, above lift_off_cm): let go, closing the gap no faster than catch_up_cm_s
    # (the smoothstep's steepest slope is 1.5x its mean), and back on the generated heel after it
    added = np.linalg.norm(np.diff((heels - raw_heels)[..., [0, 2]], axis=0), axis=-1) * 100 * fps  # cm/s
    assert 0 < added[40:].max() <= 1.5 * cfg.catch_up_cm_s
    assert gap[41].min() > 0 and gap[-1].max() < 1e-6
    np.testing.assert_array_equal(out[-5:], frames[-5:])


def test_a_heel_in_the_air_or_moving_fast_is_left_alone(standing):
    pose, sk, fps = standing
    lifted = pose.reshape(-1, 3).copy()
    lifted[:, 1] += 0.20  # the whole body 20 cm up: heels above height_on_cm
    hist, hctl, frames, traj = _glide(lifted.reshape(-1), 20, 0.005)
    out = FootLock.after_history(sk, fps, FootLockConfig(), hist, hctl).apply(frames, traj)
    np.testing.assert_array_equal(out, frames)
    hist, hctl, frames, traj = _glide(pose, 20, 0.05)  # 1 m/s: faster than speed_on_cm_s
    out = FootLock.after_history(sk, fps, FootLockConfig(), hist, hctl).apply(frames, traj)
    np.testing.assert_array_equal(out, frames)


def test_the_lock_is_causal(standing):
    """A stream locks each frame as it goes out: a prefix's output never depends on what follows."""
    pose, sk, fps = standing
    rng = np.random.default_rng(0)
    hist, hctl, frames, traj = _glide(pose, 30, 0.004)
    frames = frames + rng.normal(0, 0.01, frames.shape).astype(np.float32)  # jittering heels
    full = FootLock.after_history(sk, fps, FootLockConfig(), hist, hctl).apply(frames, traj)
    for k in (1, 7, 19):
        part = FootLock.after_history(sk, fps, FootLockConfig(), hist, hctl).apply(frames[:k], traj[:k])
        np.testing.assert_array_equal(part, full[:k])
    lock = FootLock.after_history(sk, fps, FootLockConfig(), hist, hctl)
    one_by_one = np.stack([lock.step(f, r) for f, r in zip(frames, traj)])
    np.testing.assert_array_equal(one_by_one, full)


def test_config_parses_strictly_and_round_trips_through_a_manifest(tmp_path):
    cfg = FootLockConfig(slide_off_cm=6.0, blend_frames=3, smooth=False)
    assert FootLockConfig.from_dict(cfg.to_dict()) == cfg
    assert FootLockConfig.from_dict({}) == FootLockConfig()
    for bad, field in (({"slide": 1.0}, "slide"), ({"blend_frames": 2.5}, "blend_frames"),
                       ({"speed_on_cm_s": -1.0}, "speed_on_cm_s"), ({"smooth": 1}, "smooth"),
                       ({"height_on_cm": float("nan")}, "height_on_cm"), ({"slide_fraction": 1.5}, "slide_fraction")):
        with pytest.raises(ValueError, match=field):
            FootLockConfig.from_dict(bad)
    from model.runtime.bundle import read_manifest

    manifest = read_manifest(ROOT / "modiff" / "bundles" / "default" / "manifest.json").to_dict()
    with_lock = Manifest.from_dict({**manifest, "foot_lock": cfg.to_dict()})
    assert with_lock.foot_lock == cfg and with_lock.to_dict()["foot_lock"] == cfg.to_dict()
    without = Manifest.from_dict({k: v for k, v in manifest.items() if k != "foot_lock"})
    assert without.foot_lock is None and "foot_lock" not in without.to_dict()
    with pytest.raises(ValueError, match="foot_lock"):
        Manifest.from_dict({**manifest, "foot_lock": {"blend_frames": -2}})


def test_lock_config_follows_the_request_then_the_bundle():
    mine = FootLockConfig(slide_off_cm=6.0)
    assert lock_config(mine, None) is mine and lock_config(None, None) is None  # absent: the bundle's choice
    assert lock_config(mine, True) is mine and lock_config(None, True) == FootLockConfig()
    assert lock_config(mine, False) is None


def test_the_generation_job_locks_each_frame_as_it_gives_it_out():
    """The lock is a stage of GenerationJob: a stream fed one control at a time (4 frames a step,
    prefetch, so frames are generated ahead of their controls) gives each frame out once the
    control before it is in (at the push when it was generated ahead), with the root integrated
    from the controls and heels pinned: exactly the lock applied afterwards to the network's frames
    on the whole trajectory, as a request gets it."""
    bundle = load_bundle(shipped_bundle("default"), intra_threads=1)
    m = bundle.manifest
    data = load_prepared(DATA)
    from model.eval.protocol import test_indices

    clip = data.clips[test_indices(data.segment)[0]]
    P, F = m.pose_dim, 24
    hist, hctl, ctl = clip[:T_H, :P], clip[:T_H, P:], clip[T_H:T_H + F, P:]
    job = GenerationJob(m, hist, hctl, streaming=True, frames_per_step=4, lookahead=-1, seed=3,
                        sampler=SamplerSpec("ddim", 4), foot_lock=True, keep_frames=True)
    assert job.foot_lock == (m.foot_lock or FootLockConfig())
    frames, roots, at_push = [], [], 0
    for i in range(F):
        job.push_controls(ctl[i:i + 1])
        if job.has_output:  # a frame generated ahead: its root's control has just come
            at_push += 1
            out = job.take_output()
            frames += list(out.frames)
            roots += list(out.roots)
        while job.runnable:
            res = tick(bundle, [job])
            frames += list(res.get(job, []))
            roots += list(res.roots.get(job, []))
        assert len(frames) == i + 2  # frames 0 .. i + 1: the last one's root needs control i
    job.close()
    assert job.done and at_push > F // 2
    traj = generation_trajectory(hctl[-1], ctl)
    expected = FootLock.after_history(m.skeleton, m.fps, job.foot_lock, hist, hctl, 4).apply(job.frames[:F], traj)
    np.testing.assert_array_equal(np.array(frames[:F]), expected)
    assert np.array(roots[:F]).tobytes() == traj.tobytes()
    np.testing.assert_array_equal(job.output.frames, expected)  # a kept job's output: its F frames
    assert np.abs(expected - job.frames[:F]).max() > 1e-3  # the lock pinned something
    plain = GenerationJob(m, hist, hctl, ctl, seed=3, sampler=SamplerSpec("ddim", 4))  # default: no lock
    while plain.runnable:
        tick(bundle, [plain])
    assert plain.foot_lock is None
    np.testing.assert_array_equal(plain.output.frames, plain.frames)


def test_on_a_skeleton_with_toes_the_toes_move_with_the_pinned_heel():
    """cmu21's heel joints are its ankles, with the toes below them: a pinned ankle takes its toe
    along (a rigid move), so the foot keeps its length where the lock moves the ankle."""
    from model.skeleton import CMU21

    takes = np.load(Path(__file__).resolve().parents[2] / "fixtures" / "bandai" / "test_takes.zip")
    sk, fps = CMU21, float(takes["fps"])
    assert str(takes["skeleton"]) == "cmu21"
    poses = takes["frames"][:, : sk.pose_dim].reshape(-1, sk.num_joints, 3)
    # a recorded frame with both ankles planted (cmu21 ankles stand about 8 cm above the floor)
    low = poses[:, list(sk.heels), 1].max(axis=1) < 0.09
    pose = poses[np.flatnonzero(low)[0]].reshape(-1).astype(np.float32)
    hist, hctl, frames, traj = _glide(pose, 40, 0.005)
    out = FootLock.after_history(sk, fps, FootLockConfig(slide_fraction=0.0, height_on_cm=10.0), hist, hctl
                                 ).apply(frames, traj)
    j, raw = out.reshape(40, -1, 3), frames.reshape(40, -1, 3)
    toes = [next(k for k in range(sk.num_joints) if sk.parents[k] == heel) for heel in sk.heels]
    moved = np.linalg.norm(j[:, list(sk.heels)] - raw[:, list(sk.heels)], axis=-1)
    assert moved.max() > 0.02  # the lock pinned the ankles: they no longer glide with the root
    for heel, toe in zip(sk.heels, toes):
        foot = np.linalg.norm(j[:, toe] - j[:, heel], axis=-1)
        np.testing.assert_allclose(foot, np.linalg.norm(raw[:, toe] - raw[:, heel], axis=-1), atol=1e-6)
        np.testing.assert_allclose(j[:, toe] - j[:, heel], raw[:, toe] - raw[:, heel], atol=1e-6)  # rigid
    np.testing.assert_allclose(_leg_lengths(out, sk), _leg_lengths(frames, sk), atol=1e-6)
