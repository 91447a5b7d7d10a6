"""The runtime names that service modules outside the engine side use, in one place.

The engine side (``engine``, ``served_model``, ``model_info``, ``bvh_export``, ``batcher``,
``tickets``, ``instrumented``, ``capacity``, ``streams``) imports ``model.runtime`` directly.
Every other service module that needs a runtime name takes it from here: the request schemas
(the command vocabulary, its conversion to controls, the reconstruction methods the service
offers, the sampler names and ``SamplerSpec``, the one type of a sampler choice), the settings
(a shipped bundle's name) and the process (the bundle's load error). Transports (``app``,
``routers/``, ``grpc_*``) import neither this nor the runtime: they ask the engine
(``tests/test_import_rules.py``).
"""

from __future__ import annotations

from model.runtime.bundle import BundleError, resolve_bundle, shipped_bundle
from model.runtime.commands import COMMAND_NAMES, Command, check_commands, command_controls, segment_styles
from model.runtime.reconstruction import MODEL_METHODS
from model.runtime.samplers import SAMPLER_NAMES, SamplerSpec

__all__ = ["BundleError", "COMMAND_NAMES", "Command", "MODEL_METHODS", "SAMPLER_NAMES", "SamplerSpec",
           "check_commands", "command_controls", "resolve_bundle", "segment_styles", "shipped_bundles"]


def shipped_bundles() -> list:
    """The bundles shipped in the package (directories of ``modiff/bundles`` with a manifest),
    ``default`` first, then by name."""
    root = shipped_bundle().parent
    found = sorted(p for p in root.iterdir() if (p / "manifest.json").is_file()) if root.is_dir() else []
    return sorted(found, key=lambda p: (p.name != "default", p.name))
