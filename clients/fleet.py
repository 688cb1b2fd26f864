"""A policy server's side of ``EvaluateBatch``: its robots' steps in one call per tick.

A policy server that runs one batched forward pass for N robots hands the safeguard the N results
together (``BatchEvaluator.evaluate``) and gets one answer per robot: a validated `Decision`, or a
`SafeguardError` for that robot alone (its item was refused, or the call failed or missed its
deadline, in which case every robot of the batch gets one). A robot whose answer is an error has
no decision for this tick and holds, as the single-robot loop does.

Unary, not a stream, for the reason `clients.robot.safeguard` gives: a load balancer spreads calls
over the replicas, and a stream stays on the backend it started on.
"""

from __future__ import annotations

from collections.abc import Sequence

import grpc
import numpy as np
import numpy.typing as npt

from clients.robot.control import Decision
from clients.robot.safeguard import SafeguardError, decision_from_proto, describe_rpc_error
from rewind.api.v1 import safeguard_service_pb2 as sg
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from services.common.auth import auth_metadata
from services.common.tensors import encode_tensor

_CODES = {c.value[0]: c.name for c in grpc.StatusCode}


class BatchEvaluator:
    """``evaluate(...)``: one ``EvaluateBatch`` call for many open sessions of one policy.

    channel: a gRPC channel to the safeguard; action_dim: D of the policy's actions (every wire
    decision is validated against it); token: the safeguard's bearer token, if it has one.
    """

    def __init__(self, channel: grpc.Channel, action_dim: int, *, token: str | None = None) -> None:
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self._stub = sg_grpc.SafeguardServiceStub(channel)
        self._action_dim = action_dim
        self._metadata = auth_metadata(token) if token else None

    def evaluate(
        self,
        session_ids: Sequence[str],
        step_indices: Sequence[int],
        chunks: npt.ArrayLike,
        features: npt.ArrayLike,
        proprios: npt.ArrayLike,
        *,
        deadline_s: float,
    ) -> list[Decision | SafeguardError]:
        """Robot i (``session_ids[i]`` at ``step_indices[i]``): chunks[i] (K, D), features[i]
        (d,), proprios[i] (D,), float32. Returns robot i's answer at index i."""
        n = len(session_ids)
        request = sg.EvaluateBatchRequest(
            session_ids=list(session_ids),
            step_indices=[int(t) for t in step_indices],
            chunks=encode_tensor(np.asarray(chunks, dtype=np.float32)),
            features=encode_tensor(np.asarray(features, dtype=np.float32)),
            proprios=encode_tensor(np.asarray(proprios, dtype=np.float32)),
        )
        try:
            resp = self._stub.EvaluateBatch(request, timeout=deadline_s, metadata=self._metadata)
        except grpc.RpcError as exc:
            err = SafeguardError(f"EvaluateBatch failed: {describe_rpc_error(exc)}")
            return [err] * n
        if len(resp.decisions) != n:
            err = SafeguardError(f"EvaluateBatch answered {len(resp.decisions)} decisions for {n} robots")
            return [err] * n
        failed = {
            e.index: SafeguardError(f"{_CODES.get(e.code, e.code)}: {e.message}")
            for e in resp.errors
            if e.index < n
        }
        out: list[Decision | SafeguardError] = []
        for i in range(n):
            if i in failed:
                out.append(failed[i])
                continue
            try:
                out.append(decision_from_proto(resp.decisions[i], self._action_dim))
            except SafeguardError as exc:  # a malformed wire decision: this robot holds
                out.append(exc)
        return out
