"""Bundle loading: manifest round trip, ONNX calls, and every error naming its file."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from model.runtime.bundle import BundleError, Manifest, file_sha256, load_bundle, read_manifest, write_manifest
from model.runtime.samplers import SamplerSpec
from model.skeleton import CMU21, HUMANOID3D
from tests.fixtures.bundles import AnalyticModel, make_analytic_bundle


@pytest.fixture
def bundle_copy(analytic_bundle_dir, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(analytic_bundle_dir, dst)
    return dst


def _edit_manifest(path, **changes):
    d = json.loads((path / "manifest.json").read_text())
    d.update(changes)
    (path / "manifest.json").write_text(json.dumps(d))


def test_manifest_fields_and_round_trip(analytic_bundle_dir):
    m = read_manifest(analytic_bundle_dir)
    assert (m.history_frames, m.horizon_frames, m.pose_dim, m.control_dim) == (10, 10, 45, 3)
    assert m.skeleton == HUMANOID3D
    assert m.schedule.steps == 100
    assert m.default_sampler == SamplerSpec("ddim", 20) and m.frames_per_step == 1
    assert m.context_inputs == ("memory",) and m.decoder_output == "eps"
    again = Manifest.from_dict(json.loads(json.dumps(m.to_dict())))
    assert again.to_dict() == m.to_dict()
    np.testing.assert_array_equal(again.normalization.pose_std, m.normalization.pose_std)


def test_manifest_keeps_unknown_fields(bundle_copy):
    _edit_manifest(bundle_copy, notes={"by": "tests"})
    assert read_manifest(bundle_copy).to_dict()["notes"] == {"by": "tests"}


SHIPPED = Path(__file__).resolve().parents[3] / "modiff" / "bundles"


@pytest.mark.parametrize("name", ["default", "default-int8"])
def test_a_shipped_manifest_states_the_turn_convention_in_words_and_keeps_them(name):
    """The shipped manifests state it as ``control_sign`` words: read as data, shown and written back as they are."""
    d = json.loads((SHIPPED / name / "manifest.json").read_text())
    m = Manifest.from_dict(d)
    assert m.dr_positive == "left" and m.control_sign == d["control_sign"] == "dr > 0 turns left (towards +x)"
    assert m.to_dict()["control_sign"] == d["control_sign"] and "dr_positive" not in m.to_dict()


@pytest.mark.parametrize("stated,dr_positive,words", [
    ({"dr_positive": "left"}, "left", "dr > 0 turns left (towards +x)"),
    ({"dr_positive": "right"}, "right", "dr > 0 turns right (towards -x)"),
    ({}, "left", "dr > 0 turns left (towards +x)"),
    ({"control_sign": "dr < 0 turns left"}, "right", "dr < 0 turns left"),
    ({"dr_positive": "left", "control_sign": "dr > 0 turns left"}, "left", "dr > 0 turns left"),
])
def test_the_turn_convention_is_data(analytic_bundle_dir, stated, dr_positive, words):
    d = {k: v for k, v in json.loads((analytic_bundle_dir / "manifest.json").read_text()).items()
         if k not in ("dr_positive", "control_sign")}
    m = Manifest.from_dict({**d, **stated})
    assert (m.dr_positive, m.control_sign) == (dr_positive, words)
    again = Manifest.from_dict(m.to_dict())
    assert (again.dr_positive, again.control_sign) == (dr_positive, words)
    assert "control_sign" in m.to_dict() if "control_sign" in stated else m.to_dict()["dr_positive"] == dr_positive


@pytest.mark.parametrize("stated,field", [
    ({"dr_positive": "up"}, "dr_positive"),
    ({"control_sign": "positive is anticlockwise"}, "control_sign"),
    ({"dr_positive": "right", "control_sign": "dr > 0 turns left (towards +x)"}, "control_sign"),
])
def test_a_turn_convention_that_says_neither_way_or_both_is_refused(bundle_copy, stated, field):
    _edit_manifest(bundle_copy, **stated)
    with pytest.raises(BundleError, match=f"manifest.json: {field}"):
        read_manifest(bundle_copy)


def test_encode_and_denoise_match_the_analytic_model(analytic_bundle_dir):
    b = load_bundle(analytic_bundle_dir)
    am = AnalyticModel.from_dir(analytic_bundle_dir)
    rng = np.random.default_rng(0)
    motion = rng.normal(size=(3, 10, 45)).astype(np.float32)
    control = rng.normal(size=(3, 20, 3)).astype(np.float32)
    ctx = b.encode(motion, control)
    assert set(ctx) == {"memory"} and ctx["memory"].shape == (3, 10, 45)
    x0 = am.target(motion, control)
    np.testing.assert_allclose(ctx["memory"], x0, atol=1e-5)
    y = rng.normal(size=(3, 10, 45)).astype(np.float32)
    step = np.array([100, 37, 2])
    eps = b.denoise(y, step, ctx)
    assert eps.dtype == np.float32 and eps.shape == (3, 10, 45)
    np.testing.assert_allclose(eps, am.eps(y, step, x0), rtol=1e-4, atol=1e-4)


def test_bad_call_shapes_are_caught_by_assertions(analytic_bundle_dir):
    """Input is validated at the boundary; a wrongly wired call still fails loudly, not in onnxruntime."""
    b = load_bundle(analytic_bundle_dir)
    with pytest.raises(AssertionError, match="motion"):
        b.encode(np.zeros((1, 9, 45), np.float32), np.zeros((1, 19, 3), np.float32))
    with pytest.raises(AssertionError, match="y_s"):
        b.denoise(np.zeros((2, 10, 45), np.float32), np.array([1]), {})
    with pytest.raises(AssertionError, match="control"):
        b.encode(np.zeros((1, 10, 45), np.float32), np.zeros((1, 19, 3), np.float32))


def test_sessions_have_spinning_off_and_thread_counts(analytic_bundle_dir):
    b = load_bundle(analytic_bundle_dir, intra_threads=2, inter_threads=1)
    for sess in (b._enc, b._dec):
        so = sess.get_session_options()
        assert so.intra_op_num_threads == 2
        assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_sessions_leave_out_the_skip_layer_norm_fusion(tmp_path):
    """An Add feeding a LayerNormalization stays two nodes in a bundle session (its fused kernel is
    the slower one, bench/calls.py), while onnxruntime's defaults fuse the same graph."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from model.runtime.bundle import session_options

    D = 16
    x, skip = (helper.make_tensor_value_info(n, TensorProto.FLOAT, [2, 3, D]) for n in ("x", "skip"))
    graph = helper.make_graph(
        [helper.make_node("Add", ["x", "skip"], ["s"]), helper.make_node("LayerNormalization", ["s", "g", "b"], ["y"], axis=-1)],
        "skip_ln", [x, skip], [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 3, D])],
        [helper.make_tensor("g", TensorProto.FLOAT, [D], [1.0] * D), helper.make_tensor("b", TensorProto.FLOAT, [D], [0.0] * D)])
    path = tmp_path / "skip_ln.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)

    def optimized_ops(**kwargs) -> set[str]:
        so = session_options(1, **kwargs)
        so.optimized_model_filepath = str(tmp_path / "optimized.onnx")
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        return {n.op_type for n in onnx.load(so.optimized_model_filepath).graph.node}

    assert "SkipLayerNormalization" in optimized_ops(disabled_optimizers=())
    ops = optimized_ops()
    assert ops >= {"Add", "LayerNormalization"} and "SkipLayerNormalization" not in ops


def test_write_manifest_hashes_files(bundle_copy):
    d = json.loads((bundle_copy / "manifest.json").read_text())
    d["encoder"]["sha256"] = "stale"
    m = write_manifest(bundle_copy, d)
    digest = hashlib.sha256((bundle_copy / "encoder.onnx").read_bytes()).hexdigest()
    assert m.encoder.sha256 == digest == file_sha256(bundle_copy / "encoder.onnx")
    load_bundle(bundle_copy)


def test_write_manifest_missing_graph(bundle_copy):
    d = json.loads((bundle_copy / "manifest.json").read_text())
    (bundle_copy / "decoder.onnx").unlink()
    with pytest.raises(BundleError, match="decoder.onnx"):
        write_manifest(bundle_copy, d)


def test_missing_onnx_file(bundle_copy):
    (bundle_copy / "decoder.onnx").unlink()
    with pytest.raises(BundleError, match=r"decoder\.onnx: not found"):
        load_bundle(bundle_copy)


def test_missing_manifest(bundle_copy):
    (bundle_copy / "manifest.json").unlink()
    with pytest.raises(BundleError, match=r"manifest\.json"):
        load_bundle(bundle_copy)


def test_not_a_directory(tmp_path):
    with pytest.raises(BundleError, match="nowhere"):
        load_bundle(tmp_path / "nowhere")


def test_hash_mismatch(bundle_copy):
    with open(bundle_copy / "encoder.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match=r"encoder\.onnx: sha256"):
        load_bundle(bundle_copy)


def test_corrupt_onnx(bundle_copy):
    (bundle_copy / "encoder.onnx").write_bytes(b"this is not a protobuf")
    d = json.loads((bundle_copy / "manifest.json").read_text())
    d["encoder"]["sha256"] = file_sha256(bundle_copy / "encoder.onnx")  # hash matches, content is bad
    (bundle_copy / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=r"encoder\.onnx: onnxruntime cannot load"):
        load_bundle(bundle_copy)


def test_newer_format_version(tmp_path):
    path = make_analytic_bundle(tmp_path / "b", format_version=2)
    with pytest.raises(BundleError, match=r"manifest\.json: format_version 2 is newer"):
        load_bundle(path)


def test_invalid_manifest_field(bundle_copy):
    _edit_manifest(bundle_copy, pose_dim=63)
    with pytest.raises(BundleError, match=r"manifest\.json: pose_dim"):
        load_bundle(bundle_copy)


def test_graph_window_does_not_match_manifest(bundle_copy):
    _edit_manifest(bundle_copy, history_frames=12)
    with pytest.raises(BundleError, match=r"encoder\.onnx: input 'motion' axis 1 is 10, expected 12"):
        load_bundle(bundle_copy)


def test_graph_horizon_does_not_match_manifest(bundle_copy):
    _edit_manifest(bundle_copy, horizon_frames=8, default_sampler={"name": "ddim", "steps": 20, "frames_per_step": 1})
    with pytest.raises(BundleError, match=r"encoder\.onnx: input 'control' axis 1 is 20, expected 18"):
        load_bundle(bundle_copy)


def test_graph_pose_dim_does_not_match_manifest(tmp_path):
    """A cmu21 manifest over humanoid3d graphs: the decoder's pose axis disagrees."""
    path = make_analytic_bundle(tmp_path / "b")
    other = make_analytic_bundle(tmp_path / "c", skeleton=CMU21)
    shutil.copy(other / "manifest.json", path / "manifest.json")
    d = json.loads((path / "manifest.json").read_text())
    d["encoder"]["sha256"] = file_sha256(path / "encoder.onnx")
    d["decoder"]["sha256"] = file_sha256(path / "decoder.onnx")
    (path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=r"encoder\.onnx: input 'motion' axis 2 is 45, expected 63"):
        load_bundle(path)


def test_static_batch_axis_rejected(tmp_path):
    path = make_analytic_bundle(tmp_path / "b", static_batch=1)
    with pytest.raises(BundleError, match=r"encoder\.onnx: .*static batch axis"):
        load_bundle(path)


def test_unknown_context_name(bundle_copy):
    d = json.loads((bundle_copy / "manifest.json").read_text())
    d["encoder"]["outputs"] = ["memory", "cross_k"]
    d["decoder"]["context_inputs"] = ["memory", "cross_k"]
    (bundle_copy / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=r"encoder\.onnx: output 'cross_k' missing"):
        load_bundle(bundle_copy)


def test_context_not_produced_by_encoder(bundle_copy):
    d = json.loads((bundle_copy / "manifest.json").read_text())
    d["decoder"]["context_inputs"] = ["memory", "other"]
    (bundle_copy / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(BundleError, match=r"manifest\.json: decoder\.context_inputs"):
        load_bundle(bundle_copy)


def test_row_split_gives_the_unsplit_call_and_splits_only_large_batches():
    """``row_split``: a call's rows cut into parts run on several threads, joined in order."""
    import threading
    from importlib import resources
    from pathlib import Path

    shipped = Path(str(resources.files("modiff").joinpath("bundles", "default")))
    whole, split = load_bundle(shipped), load_bundle(shipped, row_split=3)
    m = whole.manifest
    rng = np.random.default_rng(0)

    def inputs(B):
        return (rng.standard_normal((B, m.history_frames, m.pose_dim), dtype=np.float32),
                rng.standard_normal((B, m.history_frames + m.horizon_frames, m.control_dim), dtype=np.float32),
                rng.standard_normal((B, m.horizon_frames, m.pose_dim), dtype=np.float32),
                rng.integers(1, m.schedule.steps + 1, size=B).astype(np.int64))

    seen: list[tuple[str, int]] = []  # (thread name, rows) of every session call of the split bundle
    for attr in ("_enc", "_dec"):
        sess = getattr(split, attr)

        class Recording:
            def __init__(self, s):
                self._s = s

            def run(self, outputs, feed):
                seen.append((threading.current_thread().name, next(iter(feed.values())).shape[0]))
                return self._s.run(outputs, feed)

        setattr(split, attr, Recording(sess))

    motion, control, y, s = inputs(7)  # 7 rows: below two parts of MIN_SPLIT_ROWS, one call
    np.testing.assert_allclose(split.denoise(y, s, split.encode(motion, control)),
                               whole.denoise(y, s, whole.encode(motion, control)), atol=1e-5)
    assert [r for _, r in seen] == [7, 7] and split._pool is None
    seen.clear()
    motion, control, y, s = inputs(13)  # 13 rows: three parts, 4 + 4 + 5, run at once
    ca, cb = whole.encode(motion, control), split.encode(motion, control)
    for n in whole.context_inputs:
        np.testing.assert_allclose(cb[n], ca[n], atol=1e-5)
    np.testing.assert_allclose(split.denoise(y, s, cb), whole.denoise(y, s, ca), atol=1e-5)
    assert sorted(r for _, r in seen) == [4, 4, 4, 4, 5, 5]
    assert len({name for name, _ in seen}) >= 2  # the caller and the bundle's threads
    with pytest.raises(ValueError, match="row_split"):
        load_bundle(shipped, row_split=0)
