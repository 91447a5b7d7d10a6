"""The runtime names that service modules outside the engine side use, in one place.

The engine side (``engine``, ``served_model``, ``model_info``, ``bvh_export``, ``batcher``,
``tickets``, ``instrumented``, ``capacity``, ``streams``) imports ``model.runtime`` directly.
Every other service module that needs a runtime name takes it from here: the request schemas
(the command vocabulary, its conversion to controls, the reconstruction methods), the settings
(a shipped bundle's name) and the process (the bundle's load error). Transports (``app``,
``routers/``, ``grpc_*``) import neither this nor the runtime: they ask the engine
(``tests/test_import_rules.py``).
"""

from __future__ import annotations

from model.runtime.bundle import BundleError, resolve_bundle
from model.runtime.commands import COMMANDS, Command, check_commands, command_controls
from model.runtime.reconstruction import MODEL_METHODS as RECONSTRUCTION_METHODS

__all__ = ["BundleError", "COMMANDS", "Command", "RECONSTRUCTION_METHODS", "check_commands", "command_controls",
           "resolve_bundle"]
