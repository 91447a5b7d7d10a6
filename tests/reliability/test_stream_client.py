"""``tests.fixtures.live.Stream``, the one StreamGenerate client of these tests, bench.load and
bench.streams, against the live server: every control's send time and every frame's receive time,
in order; a cancel after the first frame; a stream past the capacity refused at the handshake, with
its retry-after and nothing written."""

from __future__ import annotations

import asyncio

import grpc
import httpx

from reliability_support import example_generate
from tests.fixtures.live import Stream, generate_body, stream_start_pb, stub


def test_stream_client_records_the_handshake_every_control_and_every_frame(live):
    base = example_generate(live.url, frames=1)
    c = base["controls"][0]
    capacity = int(httpx.get(live.url + "/model", timeout=10).json()["limits"]["stream_capacity"])

    async def three_chunks(_):
        for n in (1, 3, 2):
            yield [c] * n
            await asyncio.sleep(0.01)

    async def hold(_):  # one control, then the stream stays open
        yield [c]
        await asyncio.sleep(60)

    def start(k: int):
        return stream_start_pb(generate_body(base, 1, k))

    async def main():
        async with grpc.aio.insecure_channel(live.grpc_target) as channel:
            s = stub(channel)
            whole = await Stream(start(1), three_chunks, timeout=30).run(s)
            cut = await Stream(start(2), hold, cancel_after=1, timeout=30).run(s)
            holders = [Stream(start(10 + i), hold, timeout=30) for i in range(capacity)]
            tasks = [asyncio.create_task(h.run(s)) for h in holders]
            for _ in range(300):  # every holder admitted and answered
                if all(h.frames for h in holders):
                    break
                await asyncio.sleep(0.05)
            refused = await Stream(start(3), three_chunks, timeout=30).run(s)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return whole, cut, holders, refused

    whole, cut, holders, refused = asyncio.run(main())
    assert (whole.code, whole.refused) == ("OK", False)
    assert whole.frames == list(range(6)) and len(whole.sent_at) == 6 and len(whole.recv_at) == 6
    assert all(r >= t for r, t in zip(whole.recv_at, whole.sent_at))  # frame i after its control
    assert (cut.code, cut.frames) == ("CANCELLED", [0])
    assert all(h.frames == [0] for h in holders)
    assert refused.refused and refused.code == "RESOURCE_EXHAUSTED" and refused.retry_after is not None
    assert refused.frames == [] and refused.sent_at == []  # no control before the server admitted the stream
    assert all(v == 0 for v in live.wait_gauges_zero().values())
