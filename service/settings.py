"""Typed service settings (pydantic-settings), read from ``MODIFF_*`` environment variables.

Every knob of the service lives here; ``modiff serve`` flags override the environment. Nothing
else in ``service/`` reads the environment.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.runtime_api import resolve_bundle, shipped_bundles


class Settings(BaseSettings):
    """Service configuration; each field is the env var ``MODIFF_<FIELD>`` (case-insensitive)."""

    model_config = SettingsConfigDict(env_prefix="MODIFF_", extra="ignore", frozen=True)

    # Model
    bundle: Path | None = Field(None, description="one bundle to serve: a directory, or the name of a shipped "
                                "bundle (default, default-int8, styles, ...); the same as bundles=[it]")
    bundles: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="the bundles to serve, comma-separated in MODIFF_BUNDLES (directories or "
        "shipped names); each must load. Neither this nor bundle: every shipped bundle that loads on this machine")
    default_model: str | None = Field(None, description="the model a request that names none goes to (a name from "
                                      "GET /v1/models, a shipped name or a bundle directory); default: the one called "
                                      "default if served, else the first")
    warmup: bool = Field(True, description="run one short generation before reporting ready")
    precision_fallback: bool = Field(False, description="an int8 bundle that fails its precision check on this "
                                     "CPU serves its fp32 source (found beside it or shipped) instead of "
                                     "failing start-up; GET /model says which precision serves")

    # Network
    host: str = Field("127.0.0.1", description="bind address of both servers (0.0.0.0 in a container)")
    http_port: int = Field(8000, ge=0, le=65535, description="HTTP port (0: any free port)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0: any free port)")
    tls_cert: Path | None = Field(None, description="PEM certificate; with tls_key, both servers use TLS")
    tls_key: Path | None = Field(None, description="PEM private key for tls_cert")

    # Limits
    max_frames_per_request: int = Field(600, ge=1, description="frames per generate request or reconstruct clip")
    max_active_jobs: int = Field(64, ge=1, description="requests in the batch at once: generations, streams, reconstructions")
    max_streams: int = Field(64, ge=0, description="concurrent StreamGenerate calls at most (stream_capacity "
                             "admits fewer when the machine cannot serve more in real time)")
    stream_capacity: int = Field(0, ge=0, description="streams admitted at once, beyond: RESOURCE_EXHAUSTED at "
                                 "StreamStart; 0: measured at start-up by a self-benchmark (service.capacity), "
                                 "capped at max_streams")
    stream_prefetch: bool = Field(True, description="a stream without a look-ahead of its own starts a step one "
                                  "frame early, once the previous frame's control is in (its frames are ready when "
                                  "their controls arrive; a control change shows at most stream_frames_per_step "
                                  "frames later)")
    stream_load_target: float = Field(0.55, gt=0, le=1, description="self-benchmark: the share of each frame period "
                                      "the model may take (docs/BENCHMARKS.md, 'Real-time streams')")
    stream_adaptive: bool = Field(True, description="the admitted-stream limit follows what the worker achieves "
                                  "(service.admission): it starts from the self-benchmark, falls when the worker is "
                                  "overloaded or stream frames are late, rises when steps leave headroom; "
                                  "stream_capacity > 0 fixes it")
    stream_control_interval_s: float = Field(1.0, gt=0, description="the window over which the limit and the "
                                             "ladder read the worker's busy share and late frames")
    stream_busy_high: float = Field(0.98, gt=0, le=1, description="a window in which the worker was busier than "
                                    "this is overloaded (the limit falls, then the ladder moves)")
    stream_busy_low: float = Field(0.9, gt=0, le=1, description="below this busy share, with no frame late, a "
                                   "window has headroom (the limit may rise); the gap to stream_busy_high is the "
                                   "hysteresis")
    stream_late_ms: float = Field(100.0, ge=0, description="a stream frame given out more than this after its "
                                  "control arrived is late (the latency budget; 0: one frame period); a stream's "
                                  "first second is not counted")
    stream_late_share: float = Field(0.01, ge=0, le=1, description="a window with more late stream frames than "
                                     "this share is overloaded")
    stream_limit_min: int = Field(1, ge=0, description="the live limit never falls below this")
    stream_limit_decrease: float = Field(0.8, gt=0, lt=1, description="overloaded: the limit falls to this share "
                                         "of the open streams (multiplicative decrease)")
    stream_limit_increase: int = Field(2, ge=1, description="headroom: the limit rises by at most this many "
                                       "streams a window (additive increase), never past what the window's busy "
                                       "share says fits")
    stream_ladder: bool = Field(True, description="under overload, raise the frames a stream's step commits, "
                                "then end the newest streams with RESOURCE_EXHAUSTED (service.admission)")
    stream_max_frames_per_step: int = Field(8, ge=0, description="the most frames a step of a stream commits "
                                            "when the ladder raises them (0: the model's T_p; a stream may ask for "
                                            "less with max_frames_per_step)")
    stream_raise_after_s: float = Field(2.0, gt=0, description="overloaded this long: raise frames per step")
    stream_end_after_s: float = Field(3.0, gt=0, description="still late this long at the highest frames per "
                                      "step: end the newest streams above the limit")
    stream_restore_after_s: float = Field(10.0, gt=0, description="no frame late this long (and the worker below "
                                          "stream_busy_low): frames per step come back down a rung")
    stream_probe_idle_s: float = Field(5.0, ge=0, description="a model idle this long reruns its self-benchmark "
                                       "(at most every stream_probe_every_s) and takes its limit (0: never)")
    stream_probe_every_s: float = Field(30.0, gt=0, description="the least time between two idle self-benchmarks")
    stream_step_phases: bool = Field(True, description="a stream's first step commits frames_per_step - (seed mod "
                                     "frames_per_step) frames, so streams of different seeds that start together "
                                     "step in different frame periods, not all in the same one")
    finish_steps_first: int = Field(4, ge=0, description="while jobs are denoising, the batcher runs up to this "
                                    "many decoder-only ticks in a row before it encodes new steps: a started step's "
                                    "frames are out after its decoder calls, not after as many full ticks, and new "
                                    "steps batch together (0: every tick runs both graphs)")
    max_queue: int = Field(64, ge=0, description="requests waiting for a slot in the batch; beyond: 429 / RESOURCE_EXHAUSTED")
    max_batch_rows: int = Field(64, ge=1, description="rows per encoder or decoder call")
    max_stream_pending: int = Field(600, ge=1, description="controls a stream may have buffered, not yet generated")
    request_timeout_s: float = Field(60.0, gt=0, description="deadline of a unary request (a shorter gRPC deadline wins)")
    stream_idle_timeout_s: float = Field(120.0, gt=0, description="a stream with nothing to do for this long ends")
    stream_frames_per_step: int = Field(4, ge=0, description="frames a stream's autoregressive step commits, the "
                                        "last control held for those whose control has not arrived (0: the "
                                        "bundle's frames_per_step; capped at T_p): a control change shows in the "
                                        "poses at most this many frames minus one later")
    max_body_bytes: int = Field(8 << 20, ge=1024, description="largest HTTP body / gRPC message accepted (413 beyond)")
    retry_after_s: int = Field(1, ge=0, description="Retry-After sent with 429 and 503")

    # Compute
    intra_op_threads: int = Field(1, ge=0, description="onnxruntime intra-op threads per session (0: one per core); "
                                  "1 leaves the other cores to the event loop, gRPC and row_split")
    inter_op_threads: int = Field(1, ge=1, description="onnxruntime inter-op threads per session")
    row_split: int = Field(1, ge=1, description="threads across which the rows of one model call are split "
                           "(each runs onnxruntime with intra_op_threads)")

    # Operations
    log_level: str = Field("INFO", description="logging level")
    api_key: SecretStr | None = Field(None, description="when set, requests need 'Authorization: Bearer <key>'")
    metrics_enabled: bool = Field(True, description="serve /metrics")
    shutdown_grace_s: float = Field(10.0, ge=0, description="time in-flight work gets to finish on SIGTERM")

    @field_validator("bundles", mode="before")
    @classmethod
    def _comma_separated(cls, v):
        if isinstance(v, str):
            return [part.strip() for part in v.split(",") if part.strip()]
        return v

    @field_validator("default_model", mode="before")
    @classmethod
    def _empty_name_is_none(cls, v):
        return None if v == "" else v

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, v):
        return None if v in ("", None) else v

    @field_validator("tls_cert", "tls_key", "bundle", mode="before")
    @classmethod
    def _empty_path_is_none(cls, v):
        return None if v == "" else v

    @model_validator(mode="after")
    def _busy_band(self):
        if self.stream_busy_low >= self.stream_busy_high:
            raise ValueError(f"stream_busy_low ({self.stream_busy_low}) must be below stream_busy_high "
                             f"({self.stream_busy_high})")
        return self

    @model_validator(mode="after")
    def _tls_pair(self):
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key: set both (TLS) or neither")
        for name in ("tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not path.is_file():
                raise ValueError(f"{name}: file not found")
        return self

    def bundle_path(self) -> Path:
        """The first bundle directory to serve (the one bundle of a single-model server)."""
        return self.bundle_paths()[0]

    def bundle_paths(self) -> list[Path]:
        """The bundle directories to serve: ``bundles``, else ``bundle``, else every shipped bundle
        (``default`` first)."""
        if self.bundles:
            return [resolve_bundle(b) for b in self.bundles]
        if self.bundle is not None:
            return [resolve_bundle(self.bundle)]
        return shipped_bundles()

    def bundles_named(self) -> bool:
        """True when the bundles were named (each must load); False when serving every shipped one
        (one that cannot load on this machine is left out with a warning)."""
        return bool(self.bundles) or self.bundle is not None

    def tls_enabled(self) -> bool:
        """True when both a certificate and a key are configured."""
        return self.tls_cert is not None and self.tls_key is not None

    def api_key_bytes(self) -> bytes | None:
        """The configured API key as bytes, or None when auth is off."""
        return None if self.api_key is None else self.api_key.get_secret_value().encode()
