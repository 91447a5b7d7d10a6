"""A joystick over gRPC: stream controls to ``modiff serve`` and print each frame as it arrives.

Walks straight for ``--turn-at`` frames, then turns left (the control changes mid-stream), sending
one control frame every 1/``--rate`` seconds like a game pad from a second thread, and half-closes
after ``--frames``: the server answers every control with one frame, in order, then ends the call
with OK. ``modiff.client`` follows the handshake: ``client.stream(...)`` returns once the server
admitted the stream (``modiff-admission: admitted``) or raises its refusal before any control is
written (``ResourceExhausted`` with ``retry_after_s`` at capacity).

    modiff serve &                                  # HTTP :8000, gRPC :50051
    .venv/bin/python examples/grpc_stream_client.py --frames 60 --turn-at 30

``MODIFF_API_KEY`` (or ``--api-key``) is sent as ``authorization: Bearer <key>`` when set.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path

from modiff.client import GrpcClient, ModiffError, ResourceExhausted

HERE = Path(__file__).resolve().parent


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Stream controls to modiff's StreamGenerate and print the frames.")
    p.add_argument("--target", default="localhost:50051", help="gRPC address (default localhost:50051)")
    p.add_argument("--history", type=Path, default=HERE / "generate_request.json",
                   help="a /generate request body whose history starts the stream")
    p.add_argument("--frames", type=int, default=60, help="control frames to send (one frame comes back for each)")
    p.add_argument("--turn-at", type=int, default=30, help="frame from which the control turns left")
    p.add_argument("--turn-rate", type=float, default=0.05, help="yaw per frame while turning, radians (> 0: left)")
    p.add_argument("--rate", type=float, default=20.0, help="controls per second (0: all at once)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--lookahead", type=int, default=0,
                   help="future controls the server waits for before each frame (less work per frame, more latency)")
    p.add_argument("--sampler", default=None, help="NAME:STEPS, e.g. ddim:10 (default: the model's)")
    p.add_argument("--api-key", default=os.environ.get("MODIFF_API_KEY"), help="default: $MODIFF_API_KEY")
    p.add_argument("--ca-cert", type=Path, help="PEM file: connect with TLS, trusting this certificate")
    p.add_argument("--timeout", type=float, default=120.0, help="deadline of the whole call, seconds")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the server to be ready")
    return p.parse_args(argv)


def joystick(history: dict, frames: int, turn_at: int, turn_rate: float) -> list[list[float]]:
    """Walk at the history's mean speed, then the same speed with a left turn from ``turn_at`` on."""
    dz = sum(c[1] for c in history["controls"]) / len(history["controls"])
    return [[0.0, dz, turn_rate if i >= turn_at else 0.0] for i in range(frames)]


def run(args: argparse.Namespace) -> int:
    history = json.loads(args.history.read_text())["history"]
    with GrpcClient(args.target, api_key=args.api_key, root_certificates=args.ca_cert, timeout_s=10) as client:
        client.wait_ready(args.wait)  # the model loads at start-up: poll the health service
        info = client.model()
        print(f"model {info.name} {info.version}: {len(info.skeleton.joints)} joints, T_h={info.history_frames}, "
              f"default sampler {info.default_sampler}")
        controls = joystick(history, args.frames, args.turn_at, args.turn_rate)
        try:
            stream = client.stream(history, session_id="joystick-1", seed=args.seed, sampler=args.sampler,
                                   lookahead=args.lookahead or None, timeout_s=args.timeout)
        except ResourceExhausted as e:  # refused at the handshake: nothing was sent
            print(f"refused: {e.grpc_code}: {e.message} (retry after {e.retry_after_s:g} s)")
            return 1
        sent_at: list[float] = []

        def write_controls() -> None:
            try:
                for control in controls:
                    sent_at.append(time.perf_counter())
                    stream.send([control])
                    if args.rate > 0:
                        time.sleep(1.0 / args.rate)
                stream.end()  # the half-close: the remaining frames still come
            except (ModiffError, RuntimeError):
                pass  # the stream ended early: the reading side reports why

        with stream:
            writer = threading.Thread(target=write_controls, daemon=True)
            writer.start()
            latencies = []
            for frame in stream:
                latencies.append(time.perf_counter() - sent_at[frame.index])
                r = frame.root
                mark = "  <- turning" if frame.index == args.turn_at else ""
                print(f"frame {frame.index:4d}  root x={r.x:+.3f} z={r.z:+.3f} heading={r.heading:+.3f}  "
                      f"pelvis y={frame.pose[1]:.3f}  {1000 * latencies[-1]:6.1f} ms{mark}")
            writer.join()
        latencies.sort()
        print(f"{len(latencies)} frames, status OK; latency from control to frame: "
              f"median {1000 * latencies[len(latencies) // 2]:.1f} ms, max {1000 * latencies[-1]:.1f} ms")
        return 0 if len(latencies) == args.frames else 1


def main(argv: list[str] | None = None) -> int:
    try:
        return run(parse_args(argv))
    except ModiffError as e:
        print(f"error: {e.grpc_code or type(e).__name__}: {e.message}")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
