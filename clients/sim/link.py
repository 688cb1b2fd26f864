"""The client's side of the safeguard contract: open a session, step it, close it.

Every failure mode of a step (deadline exceeded, service gone, a decision for another step or
epoch) comes back as ``None``: the caller then holds its position. A client never replays an old
plan. A session that cannot be opened raises ``LinkError`` (one line: target, RPC, status).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import grpc
import numpy as np
import numpy.typing as npt

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from services.common.auth import auth_metadata
from services.common.channel import sync_channel
from services.common.convert import encode_config_override
from services.common.tensors import TensorError, decode_tensor, encode_tensor

log = logging.getLogger(__name__)
F32 = npt.NDArray[np.float32]


class LinkError(RuntimeError):
    """The safeguard refused or could not be reached for a session-level call."""


@dataclass(frozen=True, slots=True)
class SessionRefs:
    """What a session pins: the policy, a checkpoint DB and a calibration (``name@version|alias``)."""

    robot_id: str
    policy_id: str
    checkpoint_db: str
    calibration: str
    guard: bool = True
    # Safeguard settings for this session (OpenSessionRequest.config_overrides), e.g. a model's
    # own settings (rewind.model_settings).
    config_overrides: tuple[tuple[str, str | float | int | bool], ...] = ()


@dataclass(frozen=True, slots=True)
class OpenedSession:
    """An open session; ``policy`` is what it steps (None: the safeguard did not say)."""

    session_id: str
    epoch: int
    policy_digest: str
    checkpoint_db_version: str
    calibration_version: str
    policy: inf_pb2.PolicyInfo | None = None
    scene_frame: str = ""  # the calibration's scene detector's frame ("" when it reads no scene)


class SafeguardLink:
    """A blocking gRPC link to the safeguard service (one per robot)."""

    def __init__(
        self,
        target: str,
        *,
        token: str | None = None,
        timeout_s: float = 10.0,
        include_prediction: bool = False,
    ) -> None:
        """include_prediction: every Step also returns the chunk and feature (``prediction()``)."""
        self._target = target
        self._channel = sync_channel(target)
        self._stub = sg_grpc.SafeguardServiceStub(self._channel)
        self._metadata = auth_metadata(token)
        self._timeout_s = timeout_s
        self._session: OpenedSession | None = None
        self._request = sg_pb2.StepRequest(include_prediction=include_prediction)
        self._response: sg_pb2.StepResponse | None = None

    def open(self, refs: SessionRefs) -> OpenedSession:
        mode = sg_pb2.SESSION_MODE_GUARD if refs.guard else sg_pb2.SESSION_MODE_MONITOR
        try:
            resp = self._stub.OpenSession(
                sg_pb2.OpenSessionRequest(
                    robot_id=refs.robot_id,
                    policy_id=refs.policy_id,
                    checkpoint_db=refs.checkpoint_db,
                    calibration=refs.calibration,
                    mode=mode,
                    config_overrides=[encode_config_override(k, v) for k, v in refs.config_overrides],
                ),
                metadata=self._metadata,
                timeout=self._timeout_s,
            )
        except grpc.RpcError as err:
            code = err.code()
            name = code.name if isinstance(code, grpc.StatusCode) else str(code)
            details = " ".join(str(err.details() or "").split())
            raise LinkError(f"{self._target}: OpenSession failed: {name}: {details}") from err
        self._session = OpenedSession(
            session_id=resp.session_id,
            epoch=resp.session_epoch,
            policy_digest=resp.policy_digest,
            checkpoint_db_version=resp.checkpoint_db.version,
            calibration_version=resp.calibration.version,
            policy=resp.policy if resp.HasField("policy") else None,
            scene_frame=resp.scene_frame,
        )
        return self._session

    def step(
        self,
        observation: types_pb2.Observation,
        deadline_ms: int,
        scene: npt.NDArray[np.float32] | None = None,
    ) -> types_pb2.Decision | None:
        """One control step; ``None`` means: hold (and the reason was logged). scene: the step's
        (3P,) scene (StepRequest.scene), for a session with scene_match_m."""
        session = self._session
        if session is None:
            raise RuntimeError("open a session first")
        req = self._request
        req.session_id = session.session_id
        req.observation.CopyFrom(observation)
        req.deadline_ms = deadline_ms
        if scene is None:
            req.ClearField("scene")
        else:
            encode_tensor(scene, out=req.scene)
        self._response = None
        try:
            resp = self._stub.Step(req, metadata=self._metadata, timeout=deadline_ms / 1000.0)
        except grpc.RpcError as err:
            log.warning("step %d failed (%s: %s), holding", observation.step_index, err.code(), err.details())
            return None
        decision = resp.decision
        if decision.step_index != observation.step_index or decision.session_epoch < session.epoch:
            log.warning(
                "decision for step %d epoch %d answers step %d epoch %d: holding",
                decision.step_index, decision.session_epoch, observation.step_index, session.epoch,
            )  # fmt: skip
            return None
        self._response = resp
        return decision

    def prediction(self, chunk_size: int, action_dim: int, feature_dim: int) -> tuple[F32, F32] | None:
        """The (K, D) chunk and (d,) feature of the last step's answer (with ``include_prediction``),
        None when that step had none or they are malformed."""
        resp = self._response
        if resp is None or not (resp.HasField("chunk") and resp.HasField("feature")):
            return None
        try:
            chunk = decode_tensor(resp.chunk, name="chunk", dtype=np.float32, shape=(chunk_size, action_dim))
            feature = decode_tensor(resp.feature, name="feature", dtype=np.float32, shape=(feature_dim,))
        except TensorError as err:
            log.warning("malformed prediction: %s", err)
            return None
        return np.array(chunk), np.array(feature)

    def close(self) -> sg_pb2.SessionSummary | None:
        session, self._session = self._session, None
        if session is None:
            return None
        try:
            resp = self._stub.CloseSession(
                sg_pb2.CloseSessionRequest(session_id=session.session_id),
                metadata=self._metadata,
                timeout=self._timeout_s,
            )
        except grpc.RpcError as err:
            log.warning("close failed", extra={"code": str(err.code())})
            return None
        return resp.summary

    def shutdown(self) -> None:
        self._channel.close()
