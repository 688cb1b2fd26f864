"""The thin gRPC adapter between the control loop and the safeguard service.

``SafeguardClient`` opens a session and is a ``Decider``: each call is one unary ``Step`` (unary
so a load balancer can spread steps across replicas: gRPC balances per call, and a stream stays
on the backend it started on, see grpc/grpc ``doc/load-balancing.md``) with the loop's deadline as both
the server's budget and the call's gRPC timeout. Wire tensors are validated against the arm
layout before they become a ``Decision``; anything malformed raises and the loop holds.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import grpc
import numpy as np
import numpy.typing as npt

from clients.robot.control import Decision, DecisionKind
from clients.robot.mapping import PolicyInputs
from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import safeguard_service_pb2 as sg
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from services.common.auth import auth_metadata
from services.common.convert import encode_config_override
from services.common.tensors import decode_tensor, encode_tensor

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float32]

# Left for the reply to travel back: the server's budget is the call deadline minus this.
NETWORK_MARGIN_S = 0.003
MAX_TRAJECTORY_ROWS = 10_000

_MODES = {"guard": sg.SESSION_MODE_GUARD, "monitor": sg.SESSION_MODE_MONITOR}
_KINDS = {
    types_pb2.DECISION_KIND_ACT: DecisionKind.ACT,
    types_pb2.DECISION_KIND_RESPAWN: DecisionKind.RESPAWN,
    types_pb2.DECISION_KIND_HOLD: DecisionKind.HOLD,
}


class SafeguardError(RuntimeError):
    """The safeguard could not be reached or answered with an error or a malformed message."""


@dataclass(frozen=True, slots=True)
class Session:
    """An open session; ``policy`` is what it steps (None: the safeguard did not say)."""

    session_id: str
    session_epoch: int
    policy_digest: str
    checkpoint_db: str
    calibration: str
    policy: PolicyInputs | None = None
    scene_frame: str = ""  # the calibration's scene detector's frame ("" when it reads no scene)


def policy_inputs_from_proto(msg: inf_pb2.PolicyInfo) -> PolicyInputs:
    obs = msg.observation_spec
    return PolicyInputs(
        policy_id=msg.policy_id,
        digest=msg.digest,
        state_names=tuple(obs.state_names),
        action_names=tuple(msg.action_names),
        environment_state_size=obs.environment_state_size,
        cameras=tuple((c.name, c.height, c.width) for c in obs.cameras),
        position_indices=tuple(obs.position_indices),
        chunk_size=msg.chunk_size,
        feature_dim=msg.feature_dim,
        control_hz=msg.control_hz,
    )


def observation_to_proto(
    observation: Observation, *, environment_state: bool = False
) -> types_pb2.Observation:
    """The wire observation; environment_state: include the observation's (the policy reads it)."""
    msg = types_pb2.Observation(timestamp_ns=observation.timestamp_ns, step_index=observation.step_index)
    encode_tensor(np.asarray(observation.state, dtype=np.float32), out=msg.state)
    if environment_state:
        if observation.environment_state is None:
            raise SafeguardError("the policy reads environment_state and the observation has none")
        encode_tensor(np.asarray(observation.environment_state, dtype=np.float32), out=msg.environment_state)
    for name, image in observation.images.items():
        h, w, _ = image.shape
        msg.images.append(
            types_pb2.Image(
                camera=name,
                encoding=types_pb2.IMAGE_ENCODING_RAW_RGB8,
                height=h,
                width=w,
                data=np.ascontiguousarray(image).tobytes(),
            )
        )
    return msg


def decision_from_proto(msg: types_pb2.Decision, action_dim: int) -> Decision:
    """Validate a wire Decision for an arm set with ``action_dim`` action values."""
    kind = _KINDS.get(msg.kind)
    if kind is None:
        raise SafeguardError(f"decision kind {msg.kind} is unspecified or unknown")
    action = None
    if msg.HasField("action") and (kind is DecisionKind.ACT or msg.action.data):
        action = np.array(
            decode_tensor(msg.action, name="decision.action", dtype=np.float32, shape=(action_dim,)),
            copy=True,
        )
    trajectory = None
    if kind is DecisionKind.RESPAWN and not msg.HasField("respawn"):
        # The safeguard streams a respawn one row per step: the step that decides it carries the
        # whole plan, the following steps carry only their row in ``action``. A one-row
        # trajectory replaces what is left of the plan, so the arm follows the safeguard's row.
        if action is None:
            raise SafeguardError("RESPAWN decision with neither a respawn plan nor an action row")
        trajectory = action.reshape(1, action_dim)
    elif kind is DecisionKind.RESPAWN:
        trajectory = np.array(
            decode_tensor(
                msg.respawn.trajectory,
                name="respawn.trajectory",
                dtype=np.float32,
                shape=(None, action_dim),
                max_bytes=MAX_TRAJECTORY_ROWS * action_dim * 4,
            ),
            copy=True,
        )
        if trajectory.shape[0] == 0:
            raise SafeguardError("RESPAWN decision with an empty trajectory")
    if kind is DecisionKind.ACT and action is None:
        raise SafeguardError("ACT decision without an action")
    reason = msg.reason or (msg.respawn.reason if kind is DecisionKind.RESPAWN else "")
    return Decision(
        kind=kind,
        step_index=msg.step_index,
        session_epoch=msg.session_epoch,
        action=action,
        trajectory=trajectory,
        reason=reason,
    )


class SafeguardClient:
    """One robot's session with the safeguard service; callable as the loop's ``Decider``."""

    def __init__(
        self,
        channel: grpc.Channel,
        *,
        action_dim: int,
        token: str | None = None,
        include_prediction: bool = False,
    ) -> None:
        """include_prediction: ask every Step for the chunk and feature too (recording episodes)."""
        self._stub = sg_grpc.SafeguardServiceStub(channel)
        self._metadata = auth_metadata(token)
        self._action_dim = action_dim
        self._include_prediction = include_prediction
        self._environment_state = False
        self._scene: Callable[[Observation], FloatArray] | None = None
        self.session: Session | None = None

    def set_step_inputs(
        self, *, environment_state: bool = False, scene: Callable[[Observation], FloatArray] | None = None
    ) -> None:
        """What each Step sends beyond the state and images, from the observation's
        environment_state (a tracker's values): that vector itself (the policy reads it), and/or
        ``scene(observation)`` as ``StepRequest.scene`` (settings with a scene frame)."""
        self._environment_state = environment_state
        self._scene = scene

    def open_session(
        self,
        *,
        robot_id: str,
        policy_id: str = "",
        checkpoint_db: str = "",
        calibration: str = "",
        mode: str = "guard",
        config_overrides: Sequence[tuple[str, str | int | float | bool]] = (),
        timeout_s: float = 30.0,
    ) -> Session:
        """Open a session; ``config_overrides``: safeguard settings (the server checks them: a bad
        one is a `SafeguardError` naming it, with nothing opened)."""
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {sorted(_MODES)}, got {mode!r}")
        request = sg.OpenSessionRequest(
            robot_id=robot_id,
            policy_id=policy_id,
            checkpoint_db=checkpoint_db,
            calibration=calibration,
            mode=_MODES[mode],
            config_overrides=[encode_config_override(k, v) for k, v in config_overrides],
        )
        try:
            resp = self._stub.OpenSession(request, timeout=timeout_s, metadata=self._metadata)
        except grpc.RpcError as exc:
            raise SafeguardError(f"OpenSession failed: {describe_rpc_error(exc)}") from None
        if not resp.session_id:
            raise SafeguardError("OpenSession returned no session id")
        self.session = Session(
            session_id=resp.session_id,
            session_epoch=resp.session_epoch,
            policy_digest=resp.policy_digest,
            checkpoint_db=f"{resp.checkpoint_db.name}@{resp.checkpoint_db.version}",
            calibration=f"{resp.calibration.name}@{resp.calibration.version}",
            policy=policy_inputs_from_proto(resp.policy) if resp.HasField("policy") else None,
            scene_frame=resp.scene_frame,
        )
        log.info(
            "session %s (epoch %d): policy %s, checkpoint db %s, calibration %s",
            self.session.session_id,
            self.session.session_epoch,
            self.session.policy_digest,
            self.session.checkpoint_db,
            self.session.calibration,
        )
        return self.session

    def __call__(self, observation: Observation, deadline_s: float) -> Decision:
        if self.session is None:
            raise SafeguardError("no open session")
        budget_ms = max(1, int((deadline_s - NETWORK_MARGIN_S) * 1000))
        request = sg.StepRequest(
            session_id=self.session.session_id,
            observation=observation_to_proto(observation, environment_state=self._environment_state),
            deadline_ms=budget_ms,
            include_prediction=self._include_prediction,
        )
        if self._scene is not None:
            encode_tensor(self._scene(observation), out=request.scene)
        try:
            resp = self._stub.Step(request, timeout=deadline_s, metadata=self._metadata)
        except grpc.RpcError as exc:
            raise SafeguardError(f"Step failed: {describe_rpc_error(exc)}") from None
        decision = decision_from_proto(resp.decision, self._action_dim)
        if self._include_prediction and resp.HasField("chunk") and resp.HasField("feature"):
            policy = self.session.policy
            k = policy.chunk_size if policy is not None else None
            d = policy.feature_dim if policy is not None else None
            chunk = decode_tensor(resp.chunk, name="chunk", dtype=np.float32, shape=(k, self._action_dim))
            feature = decode_tensor(resp.feature, name="feature", dtype=np.float32, shape=(d,))
            decision = dataclasses.replace(
                decision, chunk=np.array(chunk, copy=True), feature=np.array(feature, copy=True)
            )
        return decision

    def close_session(self, timeout_s: float = 5.0) -> None:
        if self.session is None:
            return
        session, self.session = self.session, None
        try:
            self._stub.CloseSession(
                sg.CloseSessionRequest(session_id=session.session_id),
                timeout=timeout_s,
                metadata=self._metadata,
            )
        except grpc.RpcError as exc:
            log.warning("CloseSession %s failed: %s", session.session_id, describe_rpc_error(exc))


def describe_rpc_error(exc: grpc.RpcError) -> str:
    code = exc.code() if isinstance(exc, grpc.Call) else None
    details = exc.details() if isinstance(exc, grpc.Call) else str(exc)
    return f"{code.name if code is not None else 'UNKNOWN'}: {details}"
