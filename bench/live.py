"""The live server and its clients for the benchmarks (``Server``, request bodies and messages, ``Stream``:
test support, tests/fixtures/live.py, the one copy the reliability tests and bench.load use too), and
``bench_server`` and ``request_inputs``, which bench.streams and bench.run's sampling use."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench import REPO
from model.data.dataset import load_prepared
from tests.fixtures.live import Server, Stream, generate_body, generate_pb, spinners, stream_start_pb, stub  # noqa: F401


def bench_server(bundle: Path, threads: int, env: dict | None = None) -> Server:
    """A started server sized for a benchmark: stream and job caps of 256 (the model, not a limit,
    decides), no overload ladder (a load past the machine shows as late frames, not as streams
    raised or ended), ``threads`` onnxruntime threads; ``env``: more ``MODIFF_*`` values."""
    caps = {k: 256 for k in ("MODIFF_MAX_STREAMS", "MODIFF_STREAM_CAPACITY", "MODIFF_MAX_ACTIVE_JOBS", "MODIFF_MAX_QUEUE")}
    return Server(Path(bundle), env={**caps, "MODIFF_STREAM_LADDER": "false",  # the machine itself, no overload moves
                                     "MODIFF_INTRA_OP_THREADS": threads, "MODIFF_INTER_OP_THREADS": 1,
                                     "MODIFF_LOG_LEVEL": "WARNING", **(env or {})}).start(timeout=180.0)


def request_inputs(manifest, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw history poses (T_h, P), history controls (T_h, 3) and ``frames`` controls: the first clip of
    the skeleton's prepared data when present (realistic values), else the mean pose walking forward."""
    T_h, P = manifest.history_frames, manifest.pose_dim
    path = REPO / "data" / "prepared" / f"{manifest.skeleton.name}.npz"
    if path.is_file():
        clip = load_prepared(path).clips[0]
        future = clip[T_h:, P:]
        return clip[:T_h, :P].copy(), clip[:T_h, P:].copy(), np.tile(future, (-(-frames // len(future)), 1))[:frames]
    pose, control = manifest.normalization.pose_mean, manifest.normalization.control_mean
    return np.tile(pose, (T_h, 1)), np.tile(control, (T_h, 1)), np.tile(control, (frames, 1))
