"""A joystick over the ``/v1/stream`` WebSocket: steer with named commands, print each frame as it comes.

Sends one command frame every 1/``--rate`` seconds like a game pad (``walk`` for ``--turn-at``
frames, then ``turn-left``) from a second thread, then the end; the server answers each control
frame with one frame, in order, then ends the stream. The commands ramp on the server
(``model.runtime.commands``), so the turn comes in smoothly. Without a history the stream starts
standing in the model's mean pose. ``modiff.client.RestClient`` speaks the WebSocket for it.

    modiff serve &                                  # HTTP and WebSocket on :8000
    python examples/ws_stream_client.py --frames 60 --turn-at 30

``MODIFF_API_KEY`` (or ``--api-key``) is sent as ``Authorization: Bearer <key>`` when set.
"""

from __future__ import annotations

import argparse
import os
import threading
import time

from modiff.client import ModiffError, RestClient


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Stream commands to modiff's /v1/stream and print the frames.")
    p.add_argument("--url", default="http://localhost:8000", help="the server's HTTP address")
    p.add_argument("--frames", type=int, default=60, help="command frames to send (one frame comes back for each)")
    p.add_argument("--turn-at", type=int, default=30, help="frame from which the command is turn-left")
    p.add_argument("--rate", type=float, default=20.0, help="commands per second (0: all at once)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--sampler", default=None, help="NAME:STEPS, e.g. ddim:10 (default: the model's)")
    p.add_argument("--api-key", default=os.environ.get("MODIFF_API_KEY"), help="default: $MODIFF_API_KEY")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds for the whole stream")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    with RestClient(args.url, api_key=args.api_key) as client, \
            client.stream(session_id="ws-joystick-1", seed=args.seed, sampler=args.sampler, timeout_s=args.timeout) as stream:
        print(f"model {stream.model.name} {stream.model.version}, sampler {stream.sampler}, seed {stream.seed}; "
              f"command defaults {stream.started['commands']['defaults']}")
        sent_at: list[float] = []

        def send_commands() -> None:
            try:
                for i in range(args.frames):
                    sent_at.append(time.perf_counter())
                    stream.send([{"command": "turn-left" if i >= args.turn_at else "walk", "frames": 1}])
                    if args.rate > 0:
                        time.sleep(1.0 / args.rate)
                stream.end()  # the remaining frames still come
            except (ModiffError, RuntimeError):
                pass  # the stream ended early: the reading side reports why

        sender = threading.Thread(target=send_commands, daemon=True)
        sender.start()
        latencies = []
        for frame in stream:
            latencies.append(time.perf_counter() - sent_at[frame.index])
            r = frame.root
            mark = "  <- turning" if frame.index == args.turn_at else ""
            print(f"frame {frame.index:4d}  root x={r.x:+.3f} z={r.z:+.3f} heading={r.heading:+.3f}  "
                  f"{1000 * latencies[-1]:6.1f} ms{mark}")
        sender.join()
    latencies.sort()
    print(f"{len(latencies)} frames, ended OK; latency from command to frame: "
          f"median {1000 * latencies[len(latencies) // 2]:.1f} ms, max {1000 * latencies[-1]:.1f} ms")
    return 0 if len(latencies) == args.frames else 1


def main(argv: list[str] | None = None) -> int:
    try:
        return run(parse_args(argv))
    except ModiffError as e:
        print(f"error: {e.code}: {e.message}")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
