"""What the service says about its loaded model: ``GET /model`` / ``GetModelInfo``, the limits
request validation checks against, and example requests for the OpenAPI document."""

from __future__ import annotations

from model.runtime.bundle import Manifest
from model.runtime.precision import PrecisionCheck
from service.schemas.common import ModelLimits
from service.settings import Settings

NO_LICENSE = "NOASSERTION"  # SPDX's word for a licence the bundle does not state

# The settings a client may want to know, published under "limits" by GET /model.
LIMITS = ("max_frames_per_request", "max_active_jobs", "max_streams", "max_queue", "max_batch_rows",
          "max_stream_pending", "max_body_bytes", "request_timeout_s", "stream_idle_timeout_s")


def model_name(manifest: Manifest) -> str:
    """A model's name: the manifest's ``model.name`` (requests name the model by it)."""
    return str(manifest.model.get("name", "modiff"))


class ModelDescription:
    """A served model's facts (all from its manifest) and the service's limits.

    Args:
        manifest: the bundle's manifest.
        settings: the service settings (the limits published beside the facts).
        check: a reduced-precision bundle's check on this CPU.
        bundle: the bundle directory's name (``default``, ``styles``): a second name requests may use.
        default: whether requests that name no model go to this one.
    """

    def __init__(self, manifest: Manifest, settings: Settings, check: PrecisionCheck | None = None,
                 bundle: str = "", default: bool = True) -> None:
        self.manifest = manifest
        self.settings = settings
        self.check = check
        self.bundle = bundle
        self.default = default
        m = manifest
        self.name = model_name(m)
        self.version = str(m.model.get("version", "0"))
        self.license = m.license or NO_LICENSE
        self.styles = tuple(m.style.names) if m.style is not None else ()
        self.limits = ModelLimits(
            pose_dim=m.pose_dim, control_dim=m.control_dim, history_frames=m.history_frames,
            horizon_frames=m.horizon_frames, diffusion_steps=m.schedule.steps,
            default_sampler=m.default_sampler,
            max_frames=settings.max_frames_per_request, fps=float(m.fps), dr_positive=m.dr_positive,
            model=self.name, skeleton=m.skeleton.name, styles=self.styles,
            default_style=m.style.default if m.style is not None else None, speeds=m.command_speeds,
        )

    def ref(self) -> dict:
        """{"name", "version"} of the loaded model."""
        return {"name": self.name, "version": self.version}

    def info(self) -> dict:
        """What ``GET /model`` and ``GetModelInfo`` return (API.md), plus the service's limits."""
        m, sk = self.manifest, self.manifest.skeleton
        return {
            **self.ref(),
            "skeleton": {"name": sk.name, "joints": list(sk.joints), "parents": list(sk.parents),
                         "heels": list(sk.heels), "toes": list(sk.toes)},
            "fps": float(m.fps),
            "history_frames": m.history_frames,
            "horizon_frames": m.horizon_frames,
            "pose_dim": m.pose_dim,
            "control_dim": m.control_dim,
            "diffusion_steps": m.schedule.steps,
            "default_sampler": {"name": m.default_sampler.name, "steps": int(m.default_sampler.steps)},
            "frames_per_step": m.frames_per_step,
            "control_sign": m.control_sign,
            "foot_lock": None if m.foot_lock is None else m.foot_lock.to_dict(),
            "precision": self.precision(),
            "limits": {name: getattr(self.settings, name) for name in LIMITS},
            "license": self.license,
            "styles": list(self.styles),
            "style": None if m.style is None else m.style.to_dict(),
            "default": self.default,
            "bundle": self.bundle,
        }

    def precision(self) -> dict:
        """Which precision serves, and the result of a reduced-precision bundle's check on this CPU."""
        return {"serving": str(self.manifest.model.get("precision", "fp32")),
                "check": None if self.check is None else self.check.to_dict()}

    def _mean_pose_and_control(self) -> tuple[list[float], list[float]]:
        norm = self.manifest.normalization
        return ([round(float(v), 4) for v in norm.pose_mean], [round(float(v), 4) for v in norm.control_mean])

    def example_generate_request(self, frames: int = 4) -> dict:
        """A valid ``POST /generate`` body for the loaded model (its mean pose, walking forward)."""
        m = self.manifest
        pose, control = self._mean_pose_and_control()
        d = m.default_sampler
        return {
            "session_id": "player-7",
            "history": {"poses": [pose] * m.history_frames, "controls": [control] * m.history_frames},
            "controls": [control] * frames,
            "seed": 42,
            "sampler": {"name": d.name, "steps": int(d.steps)},
        }

    def example_reconstruct_request(self, frames: int | None = None) -> dict:
        """A valid ``POST /reconstruct`` body: the mean pose with the second half of the joints missing."""
        m = self.manifest
        F = frames or 2 * m.history_frames
        pose, control = self._mean_pose_and_control()
        kept = m.pose_dim // 2 // 3 * 3  # whole joints
        holed = pose[:kept] + [None] * (m.pose_dim - kept)
        d = m.default_sampler
        return {
            "session_id": "clip-3",
            "poses": [pose if i % 2 == 0 else holed for i in range(F)],
            "controls": [control] * F,
            "method": "paper",
            "seed": 1,
            "sampler": {"name": d.name, "steps": int(d.steps)},
        }
