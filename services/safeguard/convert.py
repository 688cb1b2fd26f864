"""Safeguard protobuf <-> domain: open requests in, decisions and session records out."""

from __future__ import annotations

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import types_pb2
from rewind.safeguard import Decision
from services.common.convert import ConversionError
from services.common.tensors import encode_tensor
from services.safeguard.model import ArtifactPin, OverrideValue, SessionMode, SessionSummary, StoredSession
from services.safeguard.sessions import OpenRequest, StepResult

_MODES = {sg_pb2.SESSION_MODE_GUARD: SessionMode.GUARD, sg_pb2.SESSION_MODE_MONITOR: SessionMode.MONITOR}


def open_request(msg: sg_pb2.OpenSessionRequest) -> OpenRequest:
    mode = _MODES.get(msg.mode)
    if mode is None:
        raise ConversionError(f"mode must be SESSION_MODE_GUARD or SESSION_MODE_MONITOR, got {msg.mode}")
    overrides: list[tuple[str, OverrideValue]] = []
    for o in msg.config_overrides:
        which = o.WhichOneof("value")
        if not o.key or which is None:
            raise ConversionError(f"config override {o.key!r} needs a key and a value")
        overrides.append((o.key, getattr(o, which)))
    if not msg.checkpoint_db or not msg.calibration:
        raise ConversionError("checkpoint_db and calibration references are required")
    return OpenRequest(
        robot_id=msg.robot_id,
        policy_id=msg.policy_id,
        checkpoint_db=msg.checkpoint_db,
        calibration=msg.calibration,
        overrides=tuple(overrides),
        mode=mode,
    )


def encode_pin(pin: ArtifactPin, out: sg_pb2.ArtifactRef) -> None:
    out.name = pin.name
    out.version = pin.version
    out.requested = pin.requested


def encode_summary(s: SessionSummary, out: sg_pb2.SessionSummary) -> None:
    out.steps = s.steps
    out.alarms = s.alarms
    out.respawns = s.respawns
    out.holds = s.holds
    out.max_tide = s.max_tide


def encode_session(rec: StoredSession, out: sg_pb2.SessionInfo) -> None:
    m = rec.meta
    out.session_id = m.session_id
    out.robot_id = m.robot_id
    out.policy_id = m.policy_id
    out.policy_digest = m.policy_digest
    encode_pin(m.checkpoint_db, out.checkpoint_db)
    encode_pin(m.calibration, out.calibration)
    out.mode = int(m.mode)  # type: ignore[assignment]
    out.session_epoch = rec.epoch
    encode_summary(rec.summary, out.summary)
    out.created_unix_ms = m.created_unix_ms
    out.updated_unix_ms = rec.updated_unix_ms


def encode_decision(result: StepResult, out: types_pb2.Decision, step_index: int) -> None:
    """Encode a decision as the answer to the request for ``step_index``.

    The wire echoes the client's step index (its clock), not the core's internal counter: a client
    that skipped a tick (e.g. it held on stale feedback) must still recognise the answer.
    """
    d: Decision = result.decision
    out.kind = int(d.kind)  # type: ignore[assignment]
    encode_tensor(d.action, out.action)
    out.tide = d.tide
    out.threshold = d.threshold
    out.failing = d.failing
    out.slot_similarities.extend(d.similarities.tolist())
    out.step_index = step_index
    out.session_epoch = result.epoch
    out.timings.inference_ms = result.inference_ms
    out.timings.safeguard_us = max(result.safeguard_us, 0)
    out.reason = d.reason
    out.detector = d.detector
    out.progress_s = d.progress_s
    out.change_score = d.change
    out.grip_score = d.grip
    out.hold_score = d.hold
    out.scene_score = d.scene
    if d.respawn is not None:
        r = out.respawn
        r.slot_index = d.respawn.slot_index
        r.slot_name = d.respawn.slot_name
        encode_tensor(d.respawn.target_action, r.target_action)
        encode_tensor(d.respawn.trajectory, r.trajectory)
        r.reason = d.respawn.reason
