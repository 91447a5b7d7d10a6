"""A joystick over the ``/v1/stream`` WebSocket: steer with named commands, print each frame as it comes.

Sends one command frame every 1/``--rate`` seconds like a game pad (``walk`` for ``--turn-at``
frames, then ``turn-left``), then ``{"end": true}``; the server answers each control frame with
one frame, in order, then ``end``. The commands ramp on the server (``model.runtime.commands``),
so the turn comes in smoothly. Uses only the ``websockets`` package and JSON.

    modiff serve &                                  # HTTP and WebSocket on :8000
    python examples/ws_stream_client.py --frames 60 --turn-at 30

``MODIFF_API_KEY`` (or ``--api-key``) is sent as ``Authorization: Bearer <key>`` when set.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import time

import websockets


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Stream commands to modiff's /v1/stream and print the frames.")
    p.add_argument("--url", default="ws://localhost:8000/v1/stream", help="WebSocket URL")
    p.add_argument("--frames", type=int, default=60, help="command frames to send (one frame comes back for each)")
    p.add_argument("--turn-at", type=int, default=30, help="frame from which the command is turn-left")
    p.add_argument("--rate", type=float, default=20.0, help="commands per second (0: all at once)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--sampler", default=None, help="NAME:STEPS, e.g. ddim:10 (default: the model's)")
    p.add_argument("--api-key", default=os.environ.get("MODIFF_API_KEY"), help="default: $MODIFF_API_KEY")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds for the whole stream")
    return p.parse_args(argv)


def start_message(seed: int, sampler: str | None) -> dict:
    """No history: the stream starts standing in the model's mean pose."""
    start: dict = {"session_id": "ws-joystick-1", "seed": seed}
    if sampler:
        name, steps = sampler.split(":")
        start["sampler"] = {"name": name, "steps": int(steps)}
    return {"start": start}


async def run(args: argparse.Namespace) -> int:
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else None
    async with websockets.connect(args.url, additional_headers=headers, open_timeout=30) as ws:
        await ws.send(json.dumps(start_message(args.seed, args.sampler)))
        started = json.loads(await ws.recv())
        if started["type"] != "started":
            print(f"error: {started.get('code')}: {started.get('message')}")
            return 1
        print(f"model {started['model']['name']} {started['model']['version']}, sampler "
              f"{started['sampler']['name']}:{started['sampler']['steps']}, seed {started['seed']}; "
              f"command defaults {started['commands']['defaults']}")
        sent_at: list[float] = []

        async def send_commands() -> None:
            for i in range(args.frames):
                command = "turn-left" if i >= args.turn_at else "walk"
                sent_at.append(time.perf_counter())
                await ws.send(json.dumps({"controls": [{"command": command, "frames": 1}]}))
                if args.rate > 0:
                    await asyncio.sleep(1.0 / args.rate)
            await ws.send(json.dumps({"end": True}))  # the remaining frames still come

        sender = asyncio.create_task(send_commands())
        latencies, last = [], None
        async for text in ws:
            msg = json.loads(text)
            if msg["type"] == "error":
                print(f"error: {msg['code']}: {msg['message']}")
                sender.cancel()
                return 1
            if msg["type"] == "end":
                last = msg
                continue
            latencies.append(time.perf_counter() - sent_at[msg["index"]])
            r = msg["root"]
            mark = "  <- turning" if msg["index"] == args.turn_at else ""
            print(f"frame {msg['index']:4d}  root x={r['x']:+.3f} z={r['z']:+.3f} heading={r['heading']:+.3f}  "
                  f"{1000 * latencies[-1]:6.1f} ms{mark}")
        await sender
        latencies.sort()
        print(f"{len(latencies)} frames, closed {ws.close_code}; latency from command to frame: "
              f"median {1000 * latencies[len(latencies) // 2]:.1f} ms, max {1000 * latencies[-1]:.1f} ms")
        return 0 if ws.close_code == 1000 and last and len(latencies) == args.frames else 1


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return asyncio.run(asyncio.wait_for(run(args), args.timeout))
    except (OSError, websockets.WebSocketException, asyncio.TimeoutError) as e:
        print(f"error: {e!r}")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
