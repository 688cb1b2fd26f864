"""The gRPC floor of a decision: the safeguard's RPCs served by handlers that do no work.

``FloorServicer`` answers ``OpenSession``, ``Evaluate``, ``StreamEvaluate``,
``StreamEvaluateBatch`` and ``CloseSession`` with responses built once at start-up: a decision
the size of the safeguard's usual one (an ACT action of D values, the detector scores, the slot
similarities). It runs on the same aio server, with the same options, as the safeguard
(`services.common.server.GrpcServer`), and its requests are parsed by the same generated
messages. What a decision costs it is what the transport costs before the safeguard does
anything: the lowest CPU per decision any Python handler behind this server can reach.

`benchmarks.services_bench` drives it with the same load generator and robot counts as the
safeguard (``grpc_floor_cpu_us_per_decision`` in results/services_bench.json).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
from collections.abc import AsyncIterator
from typing import Any

import numpy as np

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from services.common.server import GrpcServer, freeze_startup_objects
from services.common.settings import GrpcServiceSettings
from services.common.tensors import encode_tensor


def typical_decision(action_dim: int, slots: int) -> types_pb2.Decision:
    """A decision with the fields the safeguard fills on a step that acts."""
    return types_pb2.Decision(
        kind=types_pb2.DECISION_KIND_ACT,
        action=encode_tensor(np.zeros(action_dim, dtype=np.float32)),
        tide=0.0123,
        threshold=0.25,
        slot_similarities=[0.5] * slots,
        step_index=123,
        session_epoch=1,
        timings=types_pb2.DecisionTimings(safeguard_us=40),
        progress_s=0.4,
        change_score=0.01,
        grip_score=0.001,
        hold_score=-0.02,
        scene_score=0.004,
    )


class FloorServicer(sg_grpc.SafeguardServiceServicer):
    """The safeguard's call styles with constant answers (see the module docstring)."""

    def __init__(self, action_dim: int = 14, slots: int = 4) -> None:
        self._decision = typical_decision(action_dim, slots)
        self._eval = sg_pb2.EvaluateResponse(decision=self._decision)
        self._stream = sg_pb2.StreamEvaluateResponse(decision=self._decision)
        self._batches: dict[int, sg_pb2.StreamEvaluateBatchResponse] = {}
        self._ids = itertools.count()

    async def OpenSession(self, request: Any, context: Any) -> sg_pb2.OpenSessionResponse:
        return sg_pb2.OpenSessionResponse(session_id=f"floor-{next(self._ids)}", session_epoch=1)

    async def CloseSession(self, request: Any, context: Any) -> sg_pb2.CloseSessionResponse:
        return sg_pb2.CloseSessionResponse()

    async def Evaluate(self, request: Any, context: Any) -> sg_pb2.EvaluateResponse:
        return self._eval

    async def StreamEvaluate(
        self, request_iterator: AsyncIterator[Any], context: Any
    ) -> AsyncIterator[sg_pb2.StreamEvaluateResponse]:
        async for _ in request_iterator:
            yield self._stream

    async def StreamEvaluateBatch(
        self, request_iterator: AsyncIterator[Any], context: Any
    ) -> AsyncIterator[sg_pb2.StreamEvaluateBatchResponse]:
        async for req in request_iterator:
            n = len(req.session_ids)
            reply = self._batches.get(n)
            if reply is None:
                reply = self._batches[n] = sg_pb2.StreamEvaluateBatchResponse(decisions=[self._decision] * n)
            yield reply


async def serve(conn: Any) -> None:
    """Serve on a free loopback port; send the port down ``conn``, then serve until killed."""
    server = GrpcServer(GrpcServiceSettings(port=0, log_json=False))
    server.add_service(
        sg_grpc.add_SafeguardServiceServicer_to_server, FloorServicer(), "rewind.api.v1.SafeguardService"
    )
    port = await server.start()
    await server.set_serving()
    freeze_startup_objects()  # as the safeguard does after start-up
    conn.send(port)
    await server.server.wait_for_termination()


def run(conn: Any) -> None:
    """A process target (``multiprocessing`` spawn): `serve`."""
    logging.basicConfig(level=logging.WARNING)
    asyncio.run(serve(conn))
