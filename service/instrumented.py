"""A ``Bundle`` whose encoder and decoder calls are timed and counted in the service's metrics."""

from __future__ import annotations

import time

import numpy as np

from model.runtime.bundle import Bundle
from service.metrics import Metrics


class InstrumentedBundle:
    """``bundle`` with ``encode`` and ``denoise`` recorded in ``metrics`` (rows, seconds, steps)
    under the model's name."""

    def __init__(self, bundle: Bundle, metrics: Metrics, name: str) -> None:
        self._bundle = bundle
        self._metrics = metrics
        self._name = name

    def __getattr__(self, name):
        return getattr(self._bundle, name)

    def encode(self, motion_n: np.ndarray, control_n: np.ndarray, style: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """``Bundle.encode``, timed: motion (B, T_h, P), control (B, T_h + T_p, C), a styled
        bundle's style weights (B, T_h + T_p, K)."""
        t0 = time.perf_counter()
        out = self._bundle.encode(motion_n, control_n) if style is None else self._bundle.encode(motion_n, control_n, style)
        self._metrics.observe_call(self._name, "encoder", int(motion_n.shape[0]), time.perf_counter() - t0)
        return out

    def denoise(self, y_s: np.ndarray, step: np.ndarray, context: dict[str, np.ndarray]) -> np.ndarray:
        """``Bundle.denoise``, timed: y_s (B, T_p, P), step (B,)."""
        t0 = time.perf_counter()
        out = self._bundle.denoise(y_s, step, context)
        self._metrics.observe_call(self._name, "decoder", int(y_s.shape[0]), time.perf_counter() - t0)
        return out
