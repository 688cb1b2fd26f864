"""The safeguard's client of the inference service: policy specs (cached) and chunk predictions."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import grpc
import grpc.aio
import numpy as np
import numpy.typing as npt

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from rewind.api.v1 import types_pb2
from rewind.policies.base import PolicySpec
from services.common.auth import auth_metadata
from services.common.channel import aio_channel
from services.common.convert import ConversionError, policy_spec_from_proto
from services.common.tensors import TensorError, decode_tensor


class InferenceFailure(enum.Enum):
    DEADLINE = "DEADLINE_EXCEEDED"
    UNAVAILABLE = "UNAVAILABLE"
    INVALID_ARGUMENT = "INVALID_ARGUMENT"
    NOT_FOUND = "NOT_FOUND"
    BAD_RESPONSE = "BAD_RESPONSE"


class InferenceError(Exception):
    def __init__(self, failure: InferenceFailure, message: str) -> None:
        super().__init__(f"{failure.value}: {message}")
        self.failure = failure
        self.message = message


@dataclass(frozen=True, slots=True)
class Prediction:
    """chunk: (K, D) float32; feature: (d,) float32; infer_ms as the inference service measured it."""

    chunk: npt.NDArray[np.float32]
    feature: npt.NDArray[np.float32]
    infer_ms: float
    policy_digest: str


def _failure(exc: grpc.aio.AioRpcError) -> InferenceError:
    code = exc.code()
    if code == grpc.StatusCode.DEADLINE_EXCEEDED:
        return InferenceError(InferenceFailure.DEADLINE, "inference missed the step deadline")
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return InferenceError(InferenceFailure.INVALID_ARGUMENT, exc.details() or "bad observation")
    if code == grpc.StatusCode.NOT_FOUND:
        return InferenceError(InferenceFailure.NOT_FOUND, exc.details() or "unknown policy")
    return InferenceError(
        InferenceFailure.UNAVAILABLE, f"inference service: {code.name} {exc.details() or ''}"
    )


class InferenceClient:
    def __init__(self, target: str, *, token: str | None, max_message_bytes: int) -> None:
        self._channel = aio_channel(target, max_message_bytes=max_message_bytes)
        self._stub = inf_grpc.InferenceServiceStub(self._channel)
        self._metadata = auth_metadata(token)
        self._specs: dict[str, PolicySpec] = {}

    async def close(self) -> None:
        await self._channel.close(None)

    async def policy_spec(self, policy_id: str, *, timeout_s: float = 5.0) -> PolicySpec:
        """The spec of ``policy_id`` ("" = the default policy); cached per id."""
        spec = self._specs.get(policy_id)
        if spec is not None:
            return spec
        try:
            resp = await self._stub.GetPolicyInfo(
                inf_pb2.GetPolicyInfoRequest(policy_id=policy_id), timeout=timeout_s, metadata=self._metadata
            )
            spec = policy_spec_from_proto(resp.policy)
        except grpc.aio.AioRpcError as exc:
            raise _failure(exc) from exc
        except ConversionError as exc:
            raise InferenceError(InferenceFailure.BAD_RESPONSE, str(exc)) from exc
        self._specs[policy_id] = spec
        return spec

    async def predict(
        self, spec: PolicySpec, observation: types_pb2.Observation, *, timeout_s: float
    ) -> Prediction:
        request = inf_pb2.PredictChunkRequest(policy_id=spec.policy_id, observation=observation)
        try:
            resp = await self._stub.PredictChunk(request, timeout=timeout_s, metadata=self._metadata)
        except grpc.aio.AioRpcError as exc:
            raise _failure(exc) from exc
        try:
            chunk = decode_tensor(
                resp.chunk, name="chunk", dtype=np.float32, shape=(spec.chunk_size, spec.action_size)
            )
            feature = decode_tensor(resp.feature, name="feature", dtype=np.float32, shape=(spec.feature_dim,))
        except TensorError as exc:
            raise InferenceError(InferenceFailure.BAD_RESPONSE, str(exc)) from exc
        return Prediction(chunk, feature, resp.infer_ms, resp.policy_digest)  # type: ignore[arg-type]
