"""The handle of one served model: all a transport may know or do with the model it serves.

The engine owns one per loaded bundle and hands it out with ``Engine.model(name)``. A transport
reads the model's facts from it (reference, validation limits, ``GET /model``'s description,
example requests, the command vocabulary) and has it write the BVH take of a finished request;
it never sees the bundle, its manifest or ``model.runtime``. A handle is read-only once built.
"""

from __future__ import annotations

import numpy as np

from model.runtime.bundle import Bundle
from model.runtime.commands import COMMAND_NAMES
from service import bvh_export
from service.model_info import ModelDescription
from service.schemas.common import ModelLimits
from service.settings import Settings


class ServedModel:
    """One loaded model as the transports see it.

    Args:
        bundle: the loaded bundle (its manifest and, for a reduced-precision bundle, its check).
        settings: the service settings (the limits published beside the model's facts).
        default: whether requests that name no model go to this one.
    """

    def __init__(self, bundle: Bundle, settings: Settings, default: bool = True) -> None:
        self._manifest = bundle.manifest
        self._description = ModelDescription(bundle.manifest, settings, bundle.precision_check, bundle.path.name,
                                             default)

    # ------------------------------------------------------------------ facts

    @property
    def name(self) -> str:
        """The model's name (the manifest's ``model.name``)."""
        return self._description.name

    @property
    def bundle_name(self) -> str:
        """The bundle directory's name (``default``, ``styles``): requests may name the model by it too."""
        return self._description.bundle

    @property
    def default(self) -> bool:
        """True for the model that requests naming none go to."""
        return self._description.default

    @property
    def styles(self) -> tuple[str, ...]:
        """The model's styles (empty: a model without styles)."""
        return self._description.styles

    @property
    def license(self) -> str:
        """The model's licence as an SPDX id (NOASSERTION when its manifest states none)."""
        return self._description.license

    def answers_to(self, name: str) -> bool:
        """Whether a request's ``model`` means this one: its name or its bundle's name."""
        return name in (self.name, self.bundle_name)

    @property
    def version(self) -> str:
        """The model's version (the manifest's ``model.version``)."""
        return self._description.version

    @property
    def limits(self) -> ModelLimits:
        """What request validation checks against (``RequestModel.to_spec``)."""
        return self._description.limits

    def ref(self) -> dict:
        """{"name", "version"}: the ``model`` of every answer."""
        return self._description.ref()

    def info(self) -> dict:
        """The model's part of ``GET /model`` / ``GetModelInfo``, with the settings' limits."""
        return self._description.info()

    def example_generate_request(self, frames: int = 4) -> dict:
        """A valid ``POST /generate`` body for this model (its mean pose, walking forward)."""
        return self._description.example_generate_request(frames)

    def example_reconstruct_request(self, frames: int | None = None) -> dict:
        """A valid ``POST /reconstruct`` body: the mean pose with the second half of the joints missing."""
        return self._description.example_reconstruct_request(frames)

    def commands(self, style: str | None = None) -> dict:
        """The command vocabulary a stream's controls may use: {"names", "defaults" (the speeds calibrated
        for ``style``, or the model's overall ones)} and, for a styled model, "styles" (each style's)."""
        table = self._manifest.command_speeds
        out = {"names": list(COMMAND_NAMES), "defaults": table.for_style(style).to_dict()}
        if self.styles:
            out["styles"] = {name: table.for_style(name).to_dict() for name in self.styles}
        return out

    # ------------------------------------------------------------------ BVH takes (blocking: call in a thread)

    def generation_bvh(self, history_poses: np.ndarray, history_controls: np.ndarray, frames: np.ndarray,
                       trajectory: np.ndarray) -> str:
        """BVH text of a generation: the history (T_h, P), then its frames (N, P) on their trajectory (N, 3)."""
        return bvh_export.generation_bvh(self._manifest, history_poses, history_controls, frames, trajectory)

    def reconstruction_bvh(self, poses: np.ndarray, controls: np.ndarray, filled: np.ndarray) -> str:
        """BVH text of a reconstructed clip (F, P), placed along its controls (F, 3)."""
        return bvh_export.reconstruction_bvh(self._manifest, poses, controls, filled)

    def take_bvh(self, frames: np.ndarray, trajectory: np.ndarray) -> str:
        """BVH text of frames (N, P) the service sent, on their root states (N, 3)."""
        return bvh_export.take_bvh(self._manifest, frames, trajectory)
