"""A joystick over gRPC: stream controls to ``modiff serve`` and print each frame as it arrives.

Walks straight for ``--turn-at`` frames, then turns left (the control changes mid-stream), sending
one control frame every 1/``--rate`` seconds like a game pad, and half-closes after ``--frames``:
the server answers every control with one frame, in order, then ends the call with OK. It follows
the handshake: after the start message it waits for the server's initial metadata
(``modiff-admission: admitted`` or ``refused``) before it writes a control.

    modiff serve &                                  # HTTP :8000, gRPC :50051
    .venv/bin/python examples/grpc_stream_client.py --frames 60 --turn-at 30   # the service's venv: it needs grpc

Built only from the generated stubs (``modiff.v1``); ``MODIFF_API_KEY`` (or ``--api-key``) is
sent as ``authorization: Bearer <key>`` when set.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import time
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from modiff.v1 import modiff_pb2 as pb
from modiff.v1 import modiff_pb2_grpc as pb_grpc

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


def start_message(body: dict, seed: int, sampler: str | None, lookahead: int = 0) -> pb.StreamRequest:
    """The first message: session, history (poses and their controls), seed, sampler, look-ahead."""
    history = pb.History(
        poses=[pb.Pose(values=p) for p in body["history"]["poses"]],
        controls=[pb.Control(dx=c[0], dz=c[1], dr=c[2]) for c in body["history"]["controls"]],
    )
    start = pb.StreamStart(session_id="joystick-1", history=history, seed=seed)
    if sampler:
        name, steps = sampler.split(":")
        start.sampler.CopyFrom(pb.Sampler(name=name, steps=int(steps)))
    if lookahead:
        start.lookahead = lookahead
    return pb.StreamRequest(start=start)


def joystick(body: dict, frames: int, turn_at: int, turn_rate: float) -> list[pb.Control]:
    """Walk at the history's mean speed, then the same speed with a left turn from ``turn_at`` on."""
    hist = body["history"]["controls"]
    dz = sum(c[1] for c in hist) / len(hist)
    return [pb.Control(dx=0.0, dz=dz, dr=turn_rate if i >= turn_at else 0.0) for i in range(frames)]


async def wait_until_serving(channel: grpc.aio.Channel, seconds: float) -> None:
    """Poll the standard health service until MotionService is SERVING (the model loads at start)."""
    health = health_pb2_grpc.HealthStub(channel)
    request = health_pb2.HealthCheckRequest(service="modiff.v1.MotionService")
    deadline = time.monotonic() + seconds
    while True:
        try:
            reply = await health.Check(request, timeout=2, wait_for_ready=True)
            if reply.status == health_pb2.HealthCheckResponse.SERVING:
                return
        except grpc.aio.AioRpcError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"the server at the target was not ready within {seconds:g} s")
        await asyncio.sleep(0.25)


async def run(args: argparse.Namespace) -> int:
    body = json.loads(args.history.read_text())
    metadata = (("authorization", f"Bearer {args.api_key}"),) if args.api_key else ()
    if args.ca_cert:
        channel = grpc.aio.secure_channel(args.target, grpc.ssl_channel_credentials(args.ca_cert.read_bytes()))
    else:
        channel = grpc.aio.insecure_channel(args.target)
    async with channel:
        await wait_until_serving(channel, args.wait)
        stub = pb_grpc.MotionServiceStub(channel)
        info = await stub.GetModelInfo(pb.GetModelInfoRequest(), metadata=metadata, timeout=10)
        print(f"model {info.name} {info.version}: {len(info.joints)} joints, T_h={info.history_frames}, "
              f"default sampler {info.default_sampler.name}:{info.default_sampler.steps}")
        controls = joystick(body, args.frames, args.turn_at, args.turn_rate)
        sent_at: list[float] = []
        call = stub.StreamGenerate(metadata=metadata, timeout=args.timeout)
        await call.write(start_message(body, args.seed, args.sampler, args.lookahead))
        # The handshake (docs/API.md, "Streams"): wait for the server's answer to the start message
        # before writing controls. A refused stream ends with RESOURCE_EXHAUSTED and a retry-after.
        admission = dict(await call.initial_metadata()).get("modiff-admission")
        if admission != "admitted":
            status = await call.code()
            retry = dict(await call.trailing_metadata()).get("retry-after", "?")
            print(f"refused: {status.name}: {await call.details()} (retry after {retry} s)")
            return 1

        async def write_controls():
            for control in controls:
                sent_at.append(time.perf_counter())
                await call.write(pb.StreamRequest(controls=pb.ControlChunk(controls=[control])))
                if args.rate > 0:
                    await asyncio.sleep(1.0 / args.rate)
            await call.done_writing()  # the half-close: the remaining frames still come

        writer = asyncio.create_task(write_controls())
        latencies = []
        async for frame in call:
            latencies.append(time.perf_counter() - sent_at[frame.index])
            r = frame.root
            mark = "  <- turning" if frame.index == args.turn_at else ""
            print(f"frame {frame.index:4d}  root x={r.x:+.3f} z={r.z:+.3f} heading={r.heading:+.3f}  "
                  f"pelvis y={frame.pose.values[1]:.3f}  {1000 * latencies[-1]:6.1f} ms{mark}")
        await writer
        status = await call.code()
        latencies.sort()
        print(f"{len(latencies)} frames, status {status.name}; latency from control to frame: "
              f"median {1000 * latencies[len(latencies) // 2]:.1f} ms, max {1000 * latencies[-1]:.1f} ms")
        return 0 if status == grpc.StatusCode.OK and len(latencies) == args.frames else 1


def main(argv: list[str] | None = None) -> int:
    try:
        return asyncio.run(run(parse_args(argv)))
    except grpc.aio.AioRpcError as e:
        print(f"error: {e.code().name}: {e.details()}")
        return 1
    except TimeoutError as e:
        print(f"error: {e}")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
