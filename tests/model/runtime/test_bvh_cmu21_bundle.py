"""BVH takes of a ``cmu21`` bundle (model.runtime.bvh_writer over the manifest's skeleton, as
service/bvh_export.py calls it): CMU joint names, the model's own proportions, and the joint
positions read back by an independent reader (bvhio) within 1 cm, as for humanoid3d."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from model.runtime.bundle import load_bundle
from model.runtime.bvh_writer import export_bvh, poses_to_bvh
from model.runtime.commands import Command, command_controls
from model.runtime.normalization import Normalization
from model.runtime.rollout import GenerationJob, run_to_completion
from model.runtime.samplers import SamplerSpec
from model.runtime.trajectory import history_trajectory, to_world
from model.skeleton import CMU21
from tests.fixtures.bundles import make_analytic_bundle
from tests.fixtures.bvh import bvhio_positions

pytest.importorskip("bvhio")

CMU21_DATA = Path(__file__).resolve().parents[3] / "data" / "prepared" / "cmu21.npz"
TOLERANCE_M = 0.01  # the humanoid3d takes' bound (tests/service/test_bvh_api.py): 1 cm


@pytest.fixture(scope="module")
def puppet(tmp_path_factory):
    """A cmu21 analytic bundle whose frames repeat the last history pose, with statistics fitted on the
    recorded cmu21 clips: its mean pose is a CMU body of the data's proportions."""
    with np.load(CMU21_DATA, allow_pickle=False) as z:
        norm = Normalization.fit(z["clips"].astype(np.float32), CMU21.pose_dim)
    path = make_analytic_bundle(tmp_path_factory.mktemp("cmu21"), skeleton=CMU21, hold=True,
                                normalization=norm.to_dict(), styles=["elderly", "normal"])
    return load_bundle(path)


def _take(bundle):
    """A generation as the service exports it: the mean pose as history, then a walk with a left turn."""
    m = bundle.manifest
    T_h = m.history_frames
    hist = np.tile(m.normalization.pose_mean, (T_h, 1)).astype(np.float32)
    hist_c = np.tile([0.0, 0.05, 0.0], (T_h, 1)).astype(np.float32)
    controls = command_controls([Command("walk", 10), Command("turn-left", 20, turn_rate=1.5)], m.fps, m.dr_positive,
                                start=hist_c[-1])
    job = GenerationJob(m, hist, hist_c, controls, seed=0, sampler=SamplerSpec("ddim", 4), style="elderly")
    run_to_completion(bundle, [job])
    out = job.output
    poses = np.concatenate([hist, out.frames])
    path = np.concatenate([history_trajectory(hist_c), out.roots])
    observed = np.zeros((len(poses), m.skeleton.num_joints), bool)
    observed[:T_h] = True  # service.bvh_export.generation_bvh: offsets measured on the history
    return poses, path, observed


def test_a_cmu21_take_names_the_cmu_joints_in_hierarchy_order(puppet):
    m = puppet.manifest
    assert m.skeleton == CMU21
    poses, path, observed = _take(puppet)
    text = poses_to_bvh(m.skeleton, m.fps, poses, path, observed)
    names = re.findall(r"^\s*(?:ROOT|JOINT) (\S+)$", text, flags=re.M)
    assert names[0] == "Hips" and sorted(names) == sorted(CMU21.joints) and len(names) == 21
    # depth first in skeleton order: every joint comes after its parent
    for name in names[1:]:
        j = CMU21.joints.index(name)
        assert names.index(CMU21.joints[CMU21.parents[j]]) < names.index(name)
    assert f"Frames: {len(poses)}\n" in text and f"Frame Time: {1.0 / m.fps:.8f}\n" in text


def test_a_cmu21_take_has_the_bone_lengths_of_the_models_mean_pose(puppet):
    m = puppet.manifest
    poses, path, observed = _take(puppet)
    ex = export_bvh(m.skeleton, m.fps, poses, path, observed)
    mean = m.normalization.pose_mean.reshape(-1, 3).astype(np.float64)
    b = np.asarray(CMU21.bones())
    want = np.linalg.norm(mean[b[:, 1]] - mean[b[:, 0]], axis=-1)  # metres
    np.testing.assert_allclose(np.linalg.norm(ex.offsets[b[:, 1]], axis=-1), want, atol=1e-5)
    # the file's OFFSET lines are those lengths in centimetres (unit_cm)
    offsets = [np.array(v.split(), float) for v in re.findall(r"^\s*OFFSET (.+)$", ex.text, flags=re.M)]
    lengths = sorted(np.linalg.norm(o) for o in offsets)
    for length in want * CMU21.unit_cm:
        assert min(abs(x - length) for x in lengths) < 1e-3
    assert 20.0 < np.linalg.norm(mean[CMU21.heels[0]] - mean[CMU21.hips[0]]) * 100 < 120.0  # a human leg


def test_bvhio_reads_a_cmu21_take_back_to_its_joint_positions(puppet, tmp_path):
    m = puppet.manifest
    poses, path, observed = _take(puppet)
    file = tmp_path / "take.bvh"
    file.write_text(poses_to_bvh(m.skeleton, m.fps, poses, path, observed))
    got, frame_time = bvhio_positions(file, m.skeleton.joints)  # centimetres, by bvhio's kinematics
    truth = to_world(poses, path).reshape(len(poses), -1, 3)
    assert frame_time == pytest.approx(1.0 / m.fps) and got.shape == truth.shape
    err = np.linalg.norm(got / m.skeleton.unit_cm - truth, axis=-1)
    assert err.max() <= TOLERANCE_M, f"max joint error {err.max() * 100:.3f} cm"
    # the take moves and turns: the test reads a real path back, not one pose
    assert np.linalg.norm(truth[-1, 0, [0, 2]] - truth[0, 0, [0, 2]]) > 0.5
    assert abs(path[-1, 2] - path[0, 2]) > 0.5
