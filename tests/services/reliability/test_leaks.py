"""Leaks: a real safeguard process on a real Redis, 2,000 sessions opened, stepped once and
abandoned, and 20,000 steps for ids that never existed. The process's RSS and the Redis key count
stay flat (tolerances below). Before the fix this test failed: RSS grew with every abandoned
session and every unknown id (the numbers below), and the index kept every session ever opened."""

from __future__ import annotations

import asyncio
import uuid

import grpc
import grpc.aio
import pytest
from reliability_helpers import ServiceProcess, until
from svc_helpers import episode, local_setup

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from services.common.channel import aio_channel
from services.common.tensors import encode_tensor

MIB = 1024 * 1024
TTL_S = 1.0
HISTORY_MAX = 3
# Growth allowed between the measurements. Measured on a loaded 2-core machine, three runs each:
# with the leaks, +11.1 to +11.2 MiB over the 1,500 (small) sessions and +8.1 to +8.6 MiB over the
# 20,000 ids; without them, -1.3 to +0.2 MiB and +1.2 to +3.1 MiB (allocator noise, mostly in the
# first 10,000).
RSS_TOLERANCE_ABANDONED = 5 * MIB
RSS_TOLERANCE_UNKNOWN = 5 * MIB


async def test_abandoned_sessions_and_unknown_ids_leave_rss_and_redis_flat(tmp_path, redis_server):
    setup = local_setup(tmp_path / "artifacts", "1e" * 32, chunk_size=8, action_dim=4, feature_dim=12)
    step = episode(setup, 1)[0]
    c, f, p = step
    proc = ServiceProcess(
        "services.safeguard",
        {
            "REWIND_SAFEGUARD_PORT": "0",
            "REWIND_SAFEGUARD_STATE_URL": redis_server.url,
            "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(setup.root),
            "REWIND_SAFEGUARD_SESSION_TTL_S": str(TTL_S),
            # Closed sessions go to the history, bounded by its own retention: keep a few.
            "REWIND_SAFEGUARD_HISTORY_MAX_SESSIONS": str(HISTORY_MAX),
        },
    )
    client = redis_server.client()
    try:
        async with aio_channel(proc.address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            open_req = sg_pb2.OpenSessionRequest(
                robot_id="arm", checkpoint_db="db", calibration="cal", mode=1
            )

            def evaluate(sid: str) -> sg_pb2.EvaluateRequest:
                return sg_pb2.EvaluateRequest(
                    session_id=sid, step_index=0, chunk=encode_tensor(c), feature=encode_tensor(f),
                    proprio=encode_tensor(p),
                )  # fmt: skip

            async def abandon_one() -> None:
                sid = (await stub.OpenSession(open_req)).session_id
                try:
                    await stub.Evaluate(evaluate(sid))
                except grpc.aio.AioRpcError as exc:
                    # On a loaded machine the session can outlive its 1 s TTL between the two
                    # calls; expired before its first step, it is abandoned all the same.
                    if exc.code() != grpc.StatusCode.NOT_FOUND:
                        raise

            async def abandon(n: int) -> None:
                for start in range(0, n, 16):  # 16 at a time: older ones expire meanwhile
                    await asyncio.gather(*(abandon_one() for _ in range(min(16, n - start))))

            unknown_req = evaluate("")

            async def unknown_one() -> None:
                req = sg_pb2.EvaluateRequest()
                req.CopyFrom(unknown_req)
                req.session_id = uuid.uuid4().hex
                with pytest.raises(grpc.aio.AioRpcError) as err:
                    await stub.Evaluate(req)
                assert err.value.code() == grpc.StatusCode.NOT_FOUND

            async def unknown(n: int) -> None:
                for start in range(0, n, 64):
                    await asyncio.gather(*(unknown_one() for _ in range(min(64, n - start))))

            def live_keys() -> list[bytes]:
                return list(client.scan_iter(match="rewind:s:*", count=1000))

            def history_keys() -> list[bytes]:
                return list(client.scan_iter(match="rewind:h:*", count=1000))

            async def settled() -> bool:
                """Everything abandoned has expired in Redis (touching a key expires it) and the
                index has been pruned by new sessions (each opened and closed again: a closed
                session moves to the history, which keeps at most HISTORY_MAX)."""
                for key in live_keys():
                    client.exists(key)
                sid = (await stub.OpenSession(open_req)).session_id
                await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=sid))
                return not live_keys() and client.zcard("rewind:sessions") == 0

            # Warm-up: caches, gRPC buffers and allocator arenas reach their working size.
            await abandon(500)
            await unknown(2_000)
            rss_start = proc.rss_bytes()
            await abandon(1_500)  # 2,000 abandoned in all
            rss_abandoned = proc.rss_bytes()
            await unknown(10_000)
            rss_half = proc.rss_bytes()
            await unknown(10_000)  # 20,000 unknown ids in all
            rss_unknown = proc.rss_bytes()
            growth_abandoned = rss_abandoned - rss_start
            growth_unknown = rss_unknown - rss_abandoned
            print(
                f"\nRSS {rss_start / MIB:.1f} MiB; {growth_abandoned / MIB:+.2f} MiB over 1,500 abandoned "
                f"sessions; {(rss_half - rss_abandoned) / MIB:+.2f} and {(rss_unknown - rss_half) / MIB:+.2f} "
                "MiB over two rounds of 10,000 unknown ids"
            )
            assert growth_abandoned < RSS_TOLERANCE_ABANDONED
            assert growth_unknown < RSS_TOLERANCE_UNKNOWN
            await until(settled, "abandoned sessions to expire and leave the index", timeout_s=120)
            assert live_keys() == []
            assert client.zcard("rewind:sessions") == 0
            # What is left is the bounded history of the sessions settled() closed: at most
            # HISTORY_MAX records (a hash and a trace each) and their index.
            assert client.zcard("rewind:history") <= HISTORY_MAX
            assert len(history_keys()) <= 2 * HISTORY_MAX
            assert client.dbsize() == len(history_keys()) + int(client.exists("rewind:history"))
    finally:
        client.close()
        proc.stop()
