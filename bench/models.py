"""The models under test: random ``paper``/``cpu`` exports and the shipped bundle.

Speed does not need training: a randomly initialised network of a preset's size does the same
dense fp32 work as a trained one. ``random_export`` builds one through the real exporter
(``model.nn.export.export_model``: dynamo export, K/V-cached decoder, onnxruntime parity check)
into a work directory and keeps its torch weights beside it (``torch_model.pt``), so the naive
PyTorch baseline runs the very same weights. The shipped bundle (``modiff/bundles/default``) is
used for the ``cpu`` rows when it exists; its torch weights come from a training run whose
checkpoint reproduces the bundle's outputs (checked), else from ``--torch-weights``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.flops import Dims

log = logging.getLogger(__name__)

TORCH_FILE = "torch_model.pt"
# the preset -> skeleton of its data: the paper trains on CMU locomotion (21 joints, P = 63),
# the shipped cpu model on DeepMimic humanoid3d (15 joints, P = 45)
PRESET_DATA = {"paper": ("cmu21", "data/prepared/cmu21.npz"), "cpu": ("humanoid3d", "data/prepared/humanoid3d.npz")}


@dataclass
class ModelUnderTest:
    """One bundle to benchmark, with what the naive torch baseline needs."""

    label: str  # "paper (random)", "cpu (shipped)", ...
    preset: str
    bundle_dir: Path
    dims: Dims
    default_sampler: dict  # {"name", "steps", "frames_per_step"} from the manifest
    diffusion_steps: int
    torch_source: str  # where the torch weights come from (for the report)
    shipped: bool = False
    _torch_path: Path | None = None  # checkpoint.pt of a run, or torch_model.pt of a random export

    def torch_model(self):
        """(MoDiff in eval mode, Config) with this bundle's weights."""
        if self._torch_path is None:
            raise RuntimeError(f"{self.label}: no torch weights for this bundle (pass --torch-weights RUN_DIR)")
        return load_checkpoint(self._torch_path)


def load_checkpoint(path: Path):
    """(MoDiff in eval mode, Config) of a checkpoint (its EMA weights when it has them)."""
    import torch

    from model.nn.config import Config
    from model.nn.network import MoDiff

    ck = torch.load(path, map_location="cpu", weights_only=True)
    cfg = Config.from_dict(ck["config"])
    model = MoDiff(cfg.model)
    model.load_state_dict(ck.get("ema") if ck.get("ema") is not None else ck["model"])
    return model.eval(), cfg


def repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


def shipped_bundle_dir() -> Path | None:
    """``modiff/bundles/default`` when it holds a manifest, else None."""
    p = repo_root() / "modiff" / "bundles" / "default"
    return p if (p / "manifest.json").is_file() else None


def _normalization(preset: str, pose_dim: int) -> dict:
    """Statistics of the preset's prepared data when present (realistic value ranges), else unit."""
    from model.runtime.normalization import Normalization

    path = repo_root() / PRESET_DATA[preset][1]
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            clips = z["clips"]
        if clips.shape[-1] == pose_dim + 3:
            n = Normalization.fit(clips, pose_dim)
            return {k: [float(v) for v in getattr(n, k)] for k in ("pose_mean", "pose_std", "control_mean", "control_std")}
    return {"pose_mean": [0.0] * pose_dim, "pose_std": [1.0] * pose_dim, "control_mean": [0.0] * 3, "control_std": [1.0] * 3}


def random_export(preset: str, work: Path, seed: int = 0) -> ModelUnderTest:
    """A randomly initialised ``preset`` model exported through the real exporter (cached in ``work``)."""
    import torch

    from model.nn.config import get_preset
    from model.nn.export import export_model
    from model.nn.network import MoDiff
    from model.skeleton import get_skeleton

    skeleton = get_skeleton(PRESET_DATA[preset][0])
    cfg = get_preset(preset)
    cfg = cfg.replace(model={"pose_dim": skeleton.pose_dim})
    out = Path(work) / f"{preset}-random-seed{seed}"
    key = json.dumps(cfg.to_dict(), sort_keys=True)
    stamp = out / "config.json"
    if not ((out / "manifest.json").is_file() and (out / TORCH_FILE).is_file() and stamp.is_file()
            and stamp.read_text() == key):
        log.info("exporting a random %s model (P=%d) to %s", preset, skeleton.pose_dim, out)
        torch.manual_seed(seed)
        model = MoDiff(cfg.model).eval()
        export_model(
            model, cfg, out, normalization=_normalization(preset, skeleton.pose_dim), skeleton=skeleton, fps=20.0,
            training={"data": [], "licence": "benchmark: random weights, not trained", "steps": 0, "seconds": 0.0},
            name=f"bench-{preset}-random", version="0.0.0",
        )
        torch.save({"config": cfg.to_dict(), "model": model.state_dict()}, out / TORCH_FILE)
        stamp.write_text(key)
    return _from_bundle(out, label=f"{preset} (random weights)", torch_path=out / TORCH_FILE,
                        torch_source="the export's own random weights", shipped=False)


def _dims_from_manifest(manifest: dict) -> Dims:
    from model.nn.config import get_preset

    preset = manifest["model"].get("preset", "cpu")
    cfg = get_preset(preset).model
    cfg = dataclasses.replace(cfg, pose_dim=int(manifest["pose_dim"]), history_frames=int(manifest["history_frames"]),
                              horizon_frames=int(manifest["horizon_frames"]),
                              encoder=manifest["model"].get("encoder", cfg.encoder))
    return Dims.from_config(cfg)


def check_graph_dims(bundle_dir: Path, dims: Dims) -> None:
    """The encoder's cross_k output must be (B, L, H, M, Dh) of ``dims`` (else the FLOP count is wrong)."""
    import onnx

    m = onnx.load(str(Path(bundle_dir) / "encoder.onnx"), load_external_data=False)
    outs = {o.name: o for o in m.graph.output}
    if "cross_k" not in outs:
        return
    shape = [d.dim_value if d.HasField("dim_value") else None for d in outs["cross_k"].type.tensor_type.shape.dim]
    want = [None, dims.decoder_layers, dims.heads, dims.memory_tokens, dims.width // dims.heads]
    if shape[1:] != want[1:]:
        raise RuntimeError(f"{Path(bundle_dir).name}: cross_k is {shape}, the preset's dimensions give {want}: "
                           "the FLOP count would not match this bundle")


def _from_bundle(bundle_dir: Path, label: str, torch_path: Path | None, torch_source: str, shipped: bool) -> ModelUnderTest:
    manifest = json.loads((Path(bundle_dir) / "manifest.json").read_text())
    dims = _dims_from_manifest(manifest)
    check_graph_dims(bundle_dir, dims)
    return ModelUnderTest(
        label=label, preset=manifest["model"].get("preset", "?"), bundle_dir=Path(bundle_dir), dims=dims,
        default_sampler=dict(manifest["default_sampler"]), diffusion_steps=int(manifest["schedule"]["steps"]),
        torch_source=torch_source, shipped=shipped, _torch_path=torch_path,
    )


def _checkpoint_matches(ck_path: Path, bundle_dir: Path, atol: float = 1e-3) -> bool:
    """True when the run's (EMA) weights reproduce the bundle's encoder and decoder outputs."""
    from model.nn.export import check_parity

    try:
        model, cfg = load_checkpoint(ck_path)
        check_parity(model, cfg, Path(bundle_dir), batches=(2,), atol=atol)
        return True
    except Exception as e:  # a different run, a different shape, a partial file: not this bundle's weights
        log.debug("%s does not match %s: %s", ck_path, bundle_dir, e)
        return False


def find_run_checkpoint(bundle_dir: Path, extra: list[Path] = ()) -> Path | None:
    """A training checkpoint whose weights reproduce ``bundle_dir`` (explicit paths first, then runs/*)."""
    candidates = []
    for p in extra:
        p = Path(p)
        candidates.append(p / "checkpoint.pt" if p.is_dir() else p)
    runs = repo_root() / "runs"
    if runs.is_dir():
        candidates += sorted(runs.glob("*/checkpoint.pt"), key=lambda p: p.stat().st_mtime, reverse=True)
    for c in candidates:
        if c.is_file() and _checkpoint_matches(c, bundle_dir):
            return c
    return None


def cpu_model(work: Path, bundle: str | None, torch_weights: str | None) -> ModelUnderTest:
    """The ``cpu`` rows: ``--bundle``, else the shipped bundle, else a random cpu-preset export."""
    chosen = Path(bundle) if bundle else shipped_bundle_dir()
    if chosen is None:
        log.info("no shipped bundle (modiff/bundles/default): benchmarking a random cpu-preset export")
        return random_export("cpu", work)
    shipped = shipped_bundle_dir() is not None and chosen.resolve() == shipped_bundle_dir().resolve()
    ck = find_run_checkpoint(chosen, [Path(torch_weights)] if torch_weights else [])
    name = "shipped" if shipped else chosen.name
    if ck is None:
        log.warning("%s: no training checkpoint reproduces this bundle; the torch rows use random weights of "
                    "the same preset (pass --torch-weights RUN_DIR)", chosen)
        rnd = random_export(_from_bundle(chosen, "", None, "", shipped).preset, work)
        return _from_bundle(chosen, label=f"cpu ({name})", torch_path=rnd._torch_path,
                            torch_source="random weights of the same preset (no matching checkpoint found)",
                            shipped=shipped)
    return _from_bundle(chosen, label=f"cpu ({name})", torch_path=ck,
                        torch_source=f"training checkpoint {ck.parent.name}/{ck.name} (parity-checked against the bundle)",
                        shipped=shipped)


def with_frames_per_step(mut: ModelUnderTest, work: Path, frames_per_step: int) -> ModelUnderTest:
    """The same graphs with another default ``frames_per_step`` in the manifest (a copy).

    The service takes frames per step from the manifest only; this is how the engine runs a
    bundle under another setting without touching the bundle itself. Copied, not linked, so a
    bundle re-exported during a run cannot invalidate the copy's checksums.
    """
    import shutil

    from model.runtime.bundle import write_manifest

    if int(mut.default_sampler.get("frames_per_step", 1)) == frames_per_step:
        return mut
    out = Path(work) / f"{Path(mut.bundle_dir).name}-k{frames_per_step}"
    out.mkdir(parents=True, exist_ok=True)
    manifest = json.loads((Path(mut.bundle_dir) / "manifest.json").read_text())
    for part in ("encoder", "decoder"):
        f = manifest[part]["file"]
        dst = out / f
        if dst.is_symlink() or dst.exists():
            dst.unlink()
        shutil.copyfile(Path(mut.bundle_dir) / f, dst)
    manifest["default_sampler"] = {**manifest["default_sampler"], "frames_per_step": frames_per_step}
    write_manifest(out, manifest)
    return dataclasses.replace(mut, bundle_dir=out, default_sampler=dict(manifest["default_sampler"]),
                               label=f"{mut.label}, k={frames_per_step}")


def describe(mut: ModelUnderTest) -> dict:
    """What the report says about a model (no machine paths)."""
    from bench import flops as F

    d = mut.dims
    return {"label": mut.label, "preset": mut.preset, "bundle": Path(mut.bundle_dir).name, "shipped": mut.shipped,
            "dims": dataclasses.asdict(d), "default_sampler": mut.default_sampler, "diffusion_steps": mut.diffusion_steps,
            "torch_source": mut.torch_source,
            "flops": {"encoder": F.encoder_graph(d), "decoder": F.decoder_graph(d), "decoder_uncached": F.decoder_uncached(d)}}


def int8_bundle(mut: ModelUnderTest, work: Path) -> ModelUnderTest:
    """The same bundle with both graphs int8-quantized (``modiff quantize``).

    A serving variant: the runtime loads it like any bundle (same input and output names); the
    report puts its speed beside its ``modiff eval`` numbers.
    """
    from bench.calls import int8_variant

    out = int8_variant(mut.bundle_dir, work)
    return dataclasses.replace(mut, bundle_dir=out, label=f"{mut.label}, int8")
