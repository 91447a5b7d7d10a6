"""The models under test: random ``paper``/``cpu`` exports through the real exporter (their torch
weights a ``checkpoint.pt`` beside them, for the naive baseline), the shipped bundle with the training
run that reproduces it, and its int8 and frames-per-step variants (bench/README.md)."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import onnx
import torch

from bench import REPO, SHIPPED
from bench import flops as F
from model.data.dataset import load_prepared
from model.nn.config import get_preset
from model.nn.export import check_parity, export_model, load_run
from model.nn.network import MoDiff
from model.nn.train import CHECKPOINT
from model.runtime.bundle import write_manifest
from model.runtime.normalization import Normalization
from model.runtime.precision import is_source
from model.runtime.quantize import quantize_bundle
from model.skeleton import get_skeleton

log = logging.getLogger(__name__)

# the preset -> the skeleton of its data: the paper trains on CMU locomotion (21 joints, P = 63),
# the shipped cpu model on DeepMimic humanoid3d (15 joints, P = 45)
PRESET_SKELETON = {"paper": "cmu21", "cpu": "humanoid3d"}


def _manifest(bundle_dir: Path) -> dict:
    return json.loads((Path(bundle_dir) / "manifest.json").read_text())


@dataclass
class ModelUnderTest:
    """One bundle to benchmark, with what the naive torch baseline needs."""

    label: str  # "paper (random weights)", "cpu (shipped)", ...
    preset: str
    bundle_dir: Path
    dims: F.Dims
    default_sampler: dict  # {"name", "steps", "frames_per_step"} from the manifest
    diffusion_steps: int
    torch_source: str  # where the torch weights come from (for the report)
    shipped: bool = False
    torch_run: Path | None = None  # the directory of the checkpoint.pt with this bundle's weights

    def torch_model(self):
        """(MoDiff in eval mode, Config) with this bundle's weights."""
        if self.torch_run is None:
            raise RuntimeError(f"{self.label}: no torch weights for this bundle (pass --torch-weights RUN_DIR)")
        return load_run(self.torch_run)[:2]


def random_export(preset: str, work: Path) -> ModelUnderTest:
    """A randomly initialised ``preset`` model (the same dense work as a trained one) exported through
    ``model.nn.export.export_model``, with the statistics of the preset's prepared data when present;
    cached in ``work`` while the preset's config is unchanged."""
    skeleton = get_skeleton(PRESET_SKELETON[preset])
    P, cfg = skeleton.pose_dim, get_preset(preset).replace(model={"pose_dim": skeleton.pose_dim})
    out, key = Path(work) / f"{preset}-random-seed0", json.dumps(cfg.to_dict(), sort_keys=True)
    if not ((out / "manifest.json").is_file() and (out / CHECKPOINT).is_file() and (out / "config.json").is_file()
            and (out / "config.json").read_text() == key):
        log.info("exporting a random %s model (P=%d) to %s", preset, P, out)
        data = REPO / "data" / "prepared" / f"{skeleton.name}.npz"
        norm = {"pose_mean": [0.0] * P, "pose_std": [1.0] * P, "control_mean": [0.0] * 3, "control_std": [1.0] * 3}
        if data.is_file():
            n = Normalization.fit(load_prepared(data).clips, P)
            norm = {k: [float(v) for v in getattr(n, k)] for k in norm}
        torch.manual_seed(0)
        model = MoDiff(cfg.model).eval()
        export_model(model, cfg, out, normalization=norm, skeleton=skeleton, fps=20.0,
                     training={"data": [], "licence": "benchmark: random weights, not trained", "steps": 0,
                               "seconds": 0.0}, name=f"bench-{preset}-random", version="0.0.0")
        torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, out / CHECKPOINT)
        (out / "config.json").write_text(key)
    return _from_bundle(out, f"{preset} (random weights)", out, "the export's own random weights")


def _from_bundle(bundle_dir: Path, label: str, torch_run: Path | None, torch_source: str,
                 shipped: bool = False) -> ModelUnderTest:
    """The bundle's dimensions from its manifest and preset, checked against its encoder graph's
    ``cross_k`` output (else the FLOP count would not match the bundle)."""
    manifest = _manifest(bundle_dir)
    cfg = get_preset(preset := manifest["model"].get("preset", "cpu")).model
    dims = F.Dims.from_config(dataclasses.replace(
        cfg, pose_dim=int(manifest["pose_dim"]), history_frames=int(manifest["history_frames"]),
        horizon_frames=int(manifest["horizon_frames"]), encoder=manifest["model"].get("encoder", cfg.encoder)))
    graph = onnx.load(str(Path(bundle_dir) / "encoder.onnx"), load_external_data=False).graph
    cross_k = next(o for o in graph.output if o.name == "cross_k")  # (B, L, H, M, Dh)
    shape = [d.dim_value if d.HasField("dim_value") else None for d in cross_k.type.tensor_type.shape.dim]
    if shape[1:] != [dims.decoder_layers, dims.heads, dims.memory_tokens, dims.width // dims.heads]:
        raise RuntimeError(f"{Path(bundle_dir).name}: cross_k is {shape}, not what the preset's dimensions give")
    return ModelUnderTest(label, preset, Path(bundle_dir), dims, dict(manifest["default_sampler"]),
                          int(manifest["schedule"]["steps"]), torch_source, shipped, torch_run)


def find_run(bundle_dir: Path, first: str | None = None) -> Path | None:
    """A training run whose (EMA) weights reproduce ``bundle_dir``'s encoder and decoder outputs:
    ``first`` (a run directory), then ``runs/*``, newest first."""
    runs = sorted((REPO / "runs").glob("*/checkpoint.pt"), key=lambda p: p.stat().st_mtime, reverse=True)
    for run in ([Path(first)] if first else []) + [p.parent for p in runs]:
        try:
            model, cfg, _ = load_run(run)
            check_parity(model, cfg, Path(bundle_dir), batches=(2,), atol=1e-3)
            return run
        except Exception as e:  # a different run, a different shape, a partial file: not this bundle's weights
            log.debug("%s does not match %s: %s", run, bundle_dir, e)
    return None


def cpu_model(work: Path, bundle: str | None, torch_weights: str | None) -> ModelUnderTest:
    """The ``cpu`` rows: ``--bundle``, else the shipped bundle, else a random cpu-preset export."""
    if bundle is None and not (SHIPPED / "manifest.json").is_file():
        log.info("no shipped bundle (modiff/bundles/default): benchmarking a random cpu-preset export")
        return random_export("cpu", work)
    chosen = Path(bundle) if bundle else SHIPPED
    if run := find_run(chosen, torch_weights):
        source = f"training checkpoint {run.name}/checkpoint.pt (parity-checked against the bundle)"
    else:
        log.warning("%s: no training checkpoint reproduces this bundle; the torch rows use random weights of "
                    "the same preset (pass --torch-weights RUN_DIR)", chosen)
        run = random_export(_from_bundle(chosen, "", None, "").preset, work).torch_run
        source = "random weights of the same preset (no matching checkpoint found)"
    shipped = chosen.resolve() == SHIPPED.resolve()
    return _from_bundle(chosen, f"cpu ({'shipped' if shipped else chosen.name})", run, source, shipped)


def with_frames_per_step(mut: ModelUnderTest, work: Path, frames_per_step: int) -> ModelUnderTest:
    """A copy of the bundle with another default ``frames_per_step`` in its manifest (the service takes
    it from the manifest only). Copied, not linked: a bundle re-exported during a run cannot
    invalidate the copy's checksums."""
    if int(mut.default_sampler.get("frames_per_step", 1)) == frames_per_step:
        return mut
    out, manifest = Path(work) / f"{Path(mut.bundle_dir).name}-k{frames_per_step}", _manifest(mut.bundle_dir)
    out.mkdir(parents=True, exist_ok=True)
    for f in (manifest[part]["file"] for part in ("encoder", "decoder")):
        (out / f).unlink(missing_ok=True)  # an earlier version linked the graphs
        shutil.copyfile(Path(mut.bundle_dir) / f, out / f)
    manifest["default_sampler"] = {**manifest["default_sampler"], "frames_per_step": frames_per_step}
    write_manifest(out, manifest)
    return dataclasses.replace(mut, bundle_dir=out, default_sampler=dict(manifest["default_sampler"]),
                               label=f"{mut.label}, k={frames_per_step}")


def int8_bundle(mut: ModelUnderTest, work: Path) -> ModelUnderTest:
    """The same bundle with both graphs int8-quantized (``modiff quantize``) into
    ``work/NAME-int8-bundle``, redone when the source changed."""
    out = Path(work) / f"{Path(mut.bundle_dir).name}-int8-bundle"
    try:
        fresh = is_source(_manifest(mut.bundle_dir), _manifest(out)["model"]["quantized_from"])
    except (OSError, ValueError, KeyError):
        fresh = False
    if not fresh:
        quantize_bundle(mut.bundle_dir, out)
    return dataclasses.replace(mut, bundle_dir=out, label=f"{mut.label}, int8")


def describe(mut: ModelUnderTest) -> dict:
    """What the report says about a model (no machine paths)."""
    return {"label": mut.label, "preset": mut.preset, "bundle": Path(mut.bundle_dir).name, "shipped": mut.shipped,
            "dims": dataclasses.asdict(mut.dims), "default_sampler": mut.default_sampler,
            "diffusion_steps": mut.diffusion_steps, "torch_source": mut.torch_source, "flops": F.graph_flops(mut.dims)}
