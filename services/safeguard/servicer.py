"""The SafeguardService servicer: decode, call `SessionManager`, encode. Nothing else."""

from __future__ import annotations

import functools
import logging
import operator
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import grpc
import grpc.aio
import numpy as np
import numpy.typing as npt

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from services.common.convert import ConversionError, policy_info_to_proto
from services.common.tensors import TensorError, decode_tensor, encode_tensor
from services.safeguard import convert
from services.safeguard.metrics import SafeguardMetrics
from services.safeguard.sessions import ErrorKind, SessionError, SessionManager, StepResult

log = logging.getLogger(__name__)
_T = TypeVar("_T")

STATUS = {
    ErrorKind.INVALID_ARGUMENT: grpc.StatusCode.INVALID_ARGUMENT,
    ErrorKind.NOT_FOUND: grpc.StatusCode.NOT_FOUND,
    ErrorKind.FAILED_PRECONDITION: grpc.StatusCode.FAILED_PRECONDITION,
    ErrorKind.UNAVAILABLE: grpc.StatusCode.UNAVAILABLE,
    ErrorKind.ABORTED: grpc.StatusCode.ABORTED,
}


def _status(exc: Exception) -> tuple[grpc.StatusCode, str]:
    if isinstance(exc, SessionError):
        return STATUS[exc.kind], exc.message
    if isinstance(exc, ConversionError | TensorError):
        return grpc.StatusCode.INVALID_ARGUMENT, str(exc)
    # Anything else is a bug: the traceback stays in the log, the client gets no internals.
    log.error("unhandled error in a safeguard RPC", exc_info=exc)
    return grpc.StatusCode.INTERNAL, "internal error (see the safeguard log)"


def _unary(
    fn: Callable[[Any, Any, grpc.aio.ServicerContext], Awaitable[_T]],
) -> Callable[[Any, Any, grpc.aio.ServicerContext], Awaitable[_T]]:
    @functools.wraps(fn)
    async def wrapper(self: Any, request: Any, context: grpc.aio.ServicerContext) -> _T:
        try:
            return await fn(self, request, context)
        except Exception as exc:
            code, message = _status(exc)
            await context.abort(code, message)
            raise  # pragma: no cover - abort raises

    return wrapper


_DECISION = operator.attrgetter("decision")  # what a Step/Evaluate handler fills


def _whole(resp: _T) -> _T:  # what a batch handler fills
    return resp


async def _streamed(
    requests: AsyncIterator[Any],
    context: grpc.aio.ServicerContext,
    response_type: Callable[[], Any],
    handle: Callable[[Any, Any], Awaitable[object]],
    into: Callable[[Any], Any] = _DECISION,
) -> AsyncIterator[Any]:
    """One response per request, in order; the first bad request aborts the stream with its code
    (the session is unchanged by it, as for the unary call). ``handle(request, into(response))``
    fills the response (by default its ``decision``)."""
    async for request in requests:
        resp = response_type()
        try:
            await handle(request, into(resp))
        except Exception as exc:
            code, message = _status(exc)
            await context.abort(code, message)
        yield resp


def _scene(
    request: sg_pb2.StepRequest
    | sg_pb2.StreamStepsRequest
    | sg_pb2.EvaluateRequest
    | sg_pb2.StreamEvaluateRequest,
) -> npt.NDArray[np.float32] | None:
    """The request's optional scene, (3P,) float32 and finite (the session checks its size)."""
    if not request.HasField("scene"):
        return None
    return decode_tensor(request.scene, name="scene", dtype=np.float32, shape=(None,))  # type: ignore[return-value]


class SafeguardServicer(sg_grpc.SafeguardServiceServicer):
    def __init__(self, manager: SessionManager, metrics: SafeguardMetrics | None = None) -> None:
        self._m = manager
        self._metrics = metrics

    @_unary
    async def OpenSession(
        self, request: sg_pb2.OpenSessionRequest, context: grpc.aio.ServicerContext
    ) -> sg_pb2.OpenSessionResponse:
        meta, epoch = await self._m.open(convert.open_request(request))
        resp = sg_pb2.OpenSessionResponse(session_id=meta.session_id, policy_digest=meta.policy_digest)
        convert.encode_pin(meta.checkpoint_db, resp.checkpoint_db)
        convert.encode_pin(meta.calibration, resp.calibration)
        resp.session_epoch = epoch
        resp.scene_frame = self._m.scene_frame(meta.session_id)
        spec = await self._m.policy_spec(meta)
        if spec is not None:
            policy_info_to_proto(spec, resp.policy)
        return resp

    async def _step(
        self, request: sg_pb2.StepRequest | sg_pb2.StreamStepsRequest, out: types_pb2.Decision
    ) -> StepResult:
        """Step with inference and encode the decision into ``out`` (the response's own field)."""
        if not request.HasField("observation"):
            raise ConversionError("observation is required")
        result = await self._m.step(
            request.session_id, request.observation, request.deadline_ms, scene=_scene(request)
        )
        if self._metrics is not None:
            self._metrics.observe(result)
        convert.encode_decision(result, out, request.observation.step_index)
        return result

    @_unary
    async def Step(
        self, request: sg_pb2.StepRequest, context: grpc.aio.ServicerContext
    ) -> sg_pb2.StepResponse:
        resp = sg_pb2.StepResponse()
        result = await self._step(request, resp.decision)
        if request.include_prediction and result.chunk is not None and result.feature is not None:
            encode_tensor(result.chunk, out=resp.chunk)
            encode_tensor(result.feature, out=resp.feature)
        return resp

    async def StreamSteps(
        self, request_iterator: AsyncIterator[sg_pb2.StreamStepsRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[sg_pb2.StreamStepsResponse]:
        async for resp in _streamed(request_iterator, context, sg_pb2.StreamStepsResponse, self._step):
            yield resp

    async def _evaluate(
        self, request: sg_pb2.EvaluateRequest | sg_pb2.StreamEvaluateRequest, out: types_pb2.Decision
    ) -> None:
        """Decode, evaluate, and encode the decision into ``out`` (the response's own field)."""
        for name in ("chunk", "feature", "proprio"):
            if not request.HasField(name):
                raise ConversionError(f"{name} is required")
        chunk = decode_tensor(request.chunk, name="chunk", dtype=np.float32, shape=(None, None))
        feature = decode_tensor(request.feature, name="feature", dtype=np.float32, shape=(None,))
        proprio = decode_tensor(request.proprio, name="proprio", dtype=np.float32, shape=(None,))
        result = await self._m.evaluate(
            request.session_id,
            request.step_index,
            chunk,  # type: ignore[arg-type]
            feature,  # type: ignore[arg-type]
            proprio,  # type: ignore[arg-type]
            scene=_scene(request),
        )
        if self._metrics is not None:
            self._metrics.observe(result)
        convert.encode_decision(result, out, request.step_index)

    @_unary
    async def Evaluate(
        self, request: sg_pb2.EvaluateRequest, context: grpc.aio.ServicerContext
    ) -> sg_pb2.EvaluateResponse:
        resp = sg_pb2.EvaluateResponse()
        await self._evaluate(request, resp.decision)
        return resp

    async def StreamEvaluate(
        self,
        request_iterator: AsyncIterator[sg_pb2.StreamEvaluateRequest],
        context: grpc.aio.ServicerContext,
    ) -> AsyncIterator[sg_pb2.StreamEvaluateResponse]:
        async for resp in _streamed(request_iterator, context, sg_pb2.StreamEvaluateResponse, self._evaluate):
            yield resp

    async def _evaluate_batch(
        self,
        request: sg_pb2.EvaluateBatchRequest | sg_pb2.StreamEvaluateBatchRequest,
        resp: sg_pb2.EvaluateBatchResponse | sg_pb2.StreamEvaluateBatchResponse,
    ) -> None:
        """Decode the batch (one decode per tensor), evaluate every item, answer every item."""
        n = len(request.session_ids)
        if len(request.step_indices) != n:
            raise ConversionError(f"{n} session_ids but {len(request.step_indices)} step_indices")
        for name in ("chunks", "features", "proprios"):
            if not request.HasField(name):
                raise ConversionError(f"{name} is required")
        # Non-finite values are refused per item (by the manager), not for the whole batch.
        f32 = np.float32
        chunks = decode_tensor(
            request.chunks, name="chunks", dtype=f32, shape=(n, None, None), allow_nonfinite=True
        )
        features = decode_tensor(
            request.features, name="features", dtype=f32, shape=(n, None), allow_nonfinite=True
        )
        proprios = decode_tensor(
            request.proprios, name="proprios", dtype=f32, shape=(n, None), allow_nonfinite=True
        )
        scenes = None
        if request.HasField("scenes"):
            scenes = decode_tensor(
                request.scenes, name="scenes", dtype=f32, shape=(n, None), allow_nonfinite=True
            )
        steps = request.step_indices
        results = await self._m.evaluate_batch(
            request.session_ids,
            steps,
            chunks,  # type: ignore[arg-type]  # float32, checked by decode_tensor
            features,  # type: ignore[arg-type]
            proprios,  # type: ignore[arg-type]
            scenes,  # type: ignore[arg-type]
        )
        decisions = resp.decisions
        for i, result in enumerate(results):
            out = decisions.add()
            if isinstance(result, Exception):
                code, message = _status(result)
                err = resp.errors.add()
                err.index = i
                err.code = code.value[0]
                err.message = message
                continue
            if self._metrics is not None:
                self._metrics.observe(result)
            convert.encode_decision(result, out, steps[i])

    @_unary
    async def EvaluateBatch(
        self, request: sg_pb2.EvaluateBatchRequest, context: grpc.aio.ServicerContext
    ) -> sg_pb2.EvaluateBatchResponse:
        resp = sg_pb2.EvaluateBatchResponse()
        await self._evaluate_batch(request, resp)
        return resp

    async def StreamEvaluateBatch(
        self,
        request_iterator: AsyncIterator[sg_pb2.StreamEvaluateBatchRequest],
        context: grpc.aio.ServicerContext,
    ) -> AsyncIterator[sg_pb2.StreamEvaluateBatchResponse]:
        async for resp in _streamed(
            request_iterator, context, sg_pb2.StreamEvaluateBatchResponse, self._evaluate_batch, _whole
        ):
            yield resp

    @_unary
    async def GetSession(
        self, request: sg_pb2.GetSessionRequest, context: grpc.aio.ServicerContext
    ) -> sg_pb2.GetSessionResponse:
        rec = await self._m.get(request.session_id)
        resp = sg_pb2.GetSessionResponse()
        convert.encode_session(rec, resp.session)
        return resp

    @_unary
    async def CloseSession(
        self, request: sg_pb2.CloseSessionRequest, context: grpc.aio.ServicerContext
    ) -> sg_pb2.CloseSessionResponse:
        summary = await self._m.close(request.session_id)
        resp = sg_pb2.CloseSessionResponse()
        convert.encode_summary(summary, resp.summary)
        return resp
