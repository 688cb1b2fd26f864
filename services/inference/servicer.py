"""The InferenceService servicer: decode + validate the observation, batch it, encode the chunk."""

from __future__ import annotations

import logging
from collections.abc import Mapping

import grpc
import grpc.aio

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from services.common.convert import ConversionError, decode_observation, policy_info_to_proto
from services.common.tensors import encode_tensor
from services.inference.batcher import DynamicBatcher

log = logging.getLogger(__name__)


class InferenceServicer(inf_grpc.InferenceServiceServicer):
    def __init__(self, batchers: Mapping[str, DynamicBatcher], default_policy: str) -> None:
        if default_policy not in batchers:
            raise ValueError(f"default policy {default_policy!r} is not loaded")
        self._batchers = dict(batchers)
        self._default = default_policy

    async def _batcher(self, policy_id: str, context: grpc.aio.ServicerContext) -> DynamicBatcher:
        b = self._batchers.get(policy_id or self._default)
        if b is None:
            await context.abort(
                grpc.StatusCode.NOT_FOUND, f"unknown policy {policy_id!r}; serving {sorted(self._batchers)}"
            )
            raise AssertionError("unreachable")  # pragma: no cover
        return b

    async def GetPolicyInfo(
        self, request: inf_pb2.GetPolicyInfoRequest, context: grpc.aio.ServicerContext
    ) -> inf_pb2.GetPolicyInfoResponse:
        b = await self._batcher(request.policy_id, context)
        resp = inf_pb2.GetPolicyInfoResponse()
        policy_info_to_proto(b.policy.spec, resp.policy)
        return resp

    async def PredictChunk(
        self, request: inf_pb2.PredictChunkRequest, context: grpc.aio.ServicerContext
    ) -> inf_pb2.PredictChunkResponse:
        b = await self._batcher(request.policy_id, context)
        spec = b.policy.spec
        if not request.HasField("observation"):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "observation is required")
        try:
            obs = decode_observation(request.observation, spec)
        except ConversionError as exc:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        try:
            result = await b.predict(obs)
        except Exception:
            log.exception("prediction failed", extra={"policy_id": spec.policy_id})
            await context.abort(grpc.StatusCode.INTERNAL, "prediction failed (see the inference log)")
        resp = inf_pb2.PredictChunkResponse(infer_ms=result.infer_ms, policy_digest=spec.digest)
        encode_tensor(result.chunk, resp.chunk)
        encode_tensor(result.feature, resp.feature)
        return resp
