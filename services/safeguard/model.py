"""Domain records of a safeguard session as the store keeps them (no protobuf, no numpy state).

The core state itself (`rewind.safeguard.SafeguardSession`) travels as its own ``to_bytes`` blob;
these records are the metadata around it: what the session pinned at open, its running summary,
and the per-step trace the sessions view plots.
"""

from __future__ import annotations

import enum
import json
import math
import struct
from dataclasses import dataclass

OverrideValue = float | int | bool | str


class SessionMode(enum.IntEnum):
    """Mirrors ``rewind.api.v1.SessionMode`` (UNSPECIFIED is rejected at the edge)."""

    GUARD = 1
    MONITOR = 2


@dataclass(frozen=True, slots=True)
class ArtifactPin:
    """An artifact version a session pinned at open: name, sha-256 version, what was asked for."""

    name: str
    version: str
    requested: str


@dataclass(frozen=True, slots=True)
class SessionMeta:
    """What a session pinned when it was opened; never changes afterwards.

    overrides: (key, value) pairs applied to the safeguard configuration, in request order.
    slot_names: the checkpoint DB's slot names, in the order of the trace's similarities (so a
        view can label them without fetching the DB); () in records written before they were kept.
    detectors: (name, threshold) of each detector the calibration alarms on (TIDE alone:
        ``(("tide", q),)``), so a view can draw each score against its bound; thresholds of a
        suite with per-stage scales are in units of the stage's scale.
    """

    session_id: str
    robot_id: str
    policy_id: str
    policy_digest: str
    checkpoint_db: ArtifactPin
    calibration: ArtifactPin
    mode: SessionMode
    overrides: tuple[tuple[str, OverrideValue], ...]
    created_unix_ms: int
    slot_names: tuple[str, ...] = ()
    detectors: tuple[tuple[str, float], ...] = ()

    @property
    def control_hz(self) -> float:
        """The control rate the session was opened with (30 Hz unless pinned by an override)."""
        for key, value in self.overrides:
            if key == "control_hz" and not isinstance(value, str | bool):
                return float(value)
        return 30.0

    def to_json(self) -> str:
        return json.dumps(
            {
                "session_id": self.session_id,
                "robot_id": self.robot_id,
                "policy_id": self.policy_id,
                "policy_digest": self.policy_digest,
                "checkpoint_db": _pin_json(self.checkpoint_db),
                "calibration": _pin_json(self.calibration),
                "mode": int(self.mode),
                # Tagged so that a bool or an int never comes back as a float.
                "overrides": [[k, type(v).__name__, v] for k, v in self.overrides],
                "created_unix_ms": self.created_unix_ms,
                "slot_names": list(self.slot_names),
                "detectors": [[name, json_number(thr)] for name, thr in self.detectors],
            },
            separators=(",", ":"),
            allow_nan=False,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> SessionMeta:
        try:
            d = json.loads(text)
            overrides: list[tuple[str, OverrideValue]] = []
            for key, tag, value in d["overrides"]:
                caster = {"float": float, "int": int, "bool": bool, "str": str}[tag]
                overrides.append((str(key), caster(value)))
            return cls(
                session_id=str(d["session_id"]),
                robot_id=str(d["robot_id"]),
                policy_id=str(d["policy_id"]),
                policy_digest=str(d["policy_digest"]),
                checkpoint_db=_pin(d["checkpoint_db"]),
                calibration=_pin(d["calibration"]),
                mode=SessionMode(int(d["mode"])),
                overrides=tuple(overrides),
                created_unix_ms=int(d["created_unix_ms"]),
                slot_names=tuple(str(n) for n in d.get("slot_names", ())),
                detectors=tuple((str(n), _unnum(t)) for n, t in d.get("detectors", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed session metadata: {exc!r}") from exc


def _pin_json(p: ArtifactPin) -> dict[str, str]:
    return {"name": p.name, "version": p.version, "requested": p.requested}


def _pin(d: dict[str, str]) -> ArtifactPin:
    return ArtifactPin(str(d["name"]), str(d["version"]), str(d["requested"]))


@dataclass(frozen=True, slots=True)
class SessionSummary:
    """Running counts over a session; ``max_tide`` ignores steps without a TIDE (NaN)."""

    steps: int = 0
    alarms: int = 0
    respawns: int = 0
    holds: int = 0
    max_tide: float = 0.0

    def after(self, *, failing: bool, respawn: bool, hold: bool, tide: float) -> SessionSummary:
        return SessionSummary(
            steps=self.steps + 1,
            alarms=self.alarms + failing,
            respawns=self.respawns + respawn,
            holds=self.holds + hold,
            max_tide=self.max_tide if not math.isfinite(tide) else max(self.max_tide, tide),
        )


class TraceKind(enum.IntEnum):
    """Mirrors ``rewind.api.v1.DecisionKind`` for the trace (no protobuf in the store)."""

    ACT = 1
    RESPAWN = 2
    HOLD = 3


@dataclass(frozen=True, slots=True)
class TraceEntry:
    """One decision as the sessions view plots it.

    similarities: (S,) slot similarities, NaN where undefined (a HOLD, a step without a feature).
    tide, threshold and similarities may be NaN / +-inf: JSON null / "inf" / "-inf", since strict
    JSON has no literal for them.
    progress_s, change: the progress clock (s since the last slot progress) and the sudden-change
        score this step (NaN when undefined).
    respawn_slot: the target slot of a respawn that starts this step (-1: the start pose; -2: no
        respawn starts); respawn_slot_name its name; respawn_steps the trajectory's length in
        control steps; rung the recovery ladder's rung it was taken from (0: the latest valid
        checkpoint, each failed recovery one lower).
    event: ``EventKind`` value when this step is an operator event (alarm, respawn, fallback,
        hold), else "".
    steady: whether the change score's gripper gate was open (the change score could alarm):
        a fleet calibration of the change detector scores only such steps. None in entries
        written before it was kept.
    grip: the grip score this step (NaN where undefined, and in entries written before it was
        kept).
    hold: the hold score this step (NaN where undefined, and in entries written before it was
        kept).
    scene: the scene score this step (NaN where undefined, and in entries written before it was
        kept).
    """

    step_index: int
    kind: TraceKind
    tide: float
    threshold: float
    failing: bool
    similarities: tuple[float, ...]
    unix_ms: int
    reason: str = ""
    detector: str = ""  # which detectors fired ("" when none)
    progress_s: float = math.nan
    change: float = math.nan
    respawn_slot: int = -2
    respawn_slot_name: str = ""
    respawn_steps: int = 0
    rung: int = 0
    event: str = ""
    steady: bool | None = None
    grip: float = math.nan
    hold: float = math.nan
    scene: float = math.nan

    def to_json(self) -> str:
        return json.dumps(
            [
                self.step_index,
                int(self.kind),
                json_number(self.tide),
                json_number(self.threshold),
                self.failing,
                [json_number(round(s, 5)) for s in self.similarities],
                self.unix_ms,
                self.reason,
                self.detector,
                json_number(self.progress_s),
                json_number(self.change),
                self.respawn_slot,
                self.respawn_slot_name,
                self.respawn_steps,
                self.rung,
                self.event,
                self.steady,
                json_number(self.grip),
                json_number(self.hold),
                json_number(self.scene),
            ],
            separators=(",", ":"),
            allow_nan=False,
        )

    def to_bytes(self) -> bytes:
        """The compact form the Redis store appends every step (no JSON on the step path):
        a fixed little-endian header, the similarities as float32, then four length-prefixed
        UTF-8 strings (reason, detector, respawn slot name, event). `from_stored` reads it back,
        and the JSON entries written before it."""
        texts = [t.encode() for t in (self.reason, self.detector, self.respawn_slot_name, self.event)]
        n = len(self.similarities)
        return b"".join(
            (
                _TRACE_HEAD.pack(
                    _TRACE_MAGIC,
                    self.step_index,
                    int(self.kind),
                    self.tide,
                    self.threshold,
                    self.failing,
                    self.unix_ms,
                    self.progress_s,
                    self.change,
                    self.grip,
                    self.hold,
                    self.scene,
                    self.respawn_slot,
                    self.respawn_steps,
                    self.rung,
                    _STEADY_CODE[self.steady],
                    n,
                    *(len(t) for t in texts),
                ),
                struct.pack(f"<{n}f", *self.similarities),
                *texts,
            )
        )

    @classmethod
    def from_stored(cls, data: bytes) -> TraceEntry:
        """An entry as a store keeps it: `to_bytes` form, or the JSON of older records."""
        if not data or data[0] not in _TRACE_HEADS:
            return cls.from_json(data)
        head = _TRACE_HEADS[data[0]]
        if len(data) < head.size:
            raise ValueError(f"trace entry too short ({len(data)} bytes)")
        if data[0] == _TRACE_MAGIC:
            (_, step, kind, tide, threshold, failing, unix_ms, progress_s, change, grip, hold, scene,
             slot, steps, rung, steady, n, *lengths) = head.unpack_from(data)  # fmt: skip
        elif data[0] == _TRACE_MAGIC_V3:  # written before the scene score was kept
            (_, step, kind, tide, threshold, failing, unix_ms, progress_s, change, grip, hold, slot,
             steps, rung, steady, n, *lengths) = head.unpack_from(data)  # fmt: skip
            scene = math.nan
        elif data[0] == _TRACE_MAGIC_V2:  # ... and before the hold score was
            (_, step, kind, tide, threshold, failing, unix_ms, progress_s, change, grip, slot, steps,
             rung, steady, n, *lengths) = head.unpack_from(data)  # fmt: skip
            hold = scene = math.nan
        else:  # ... and before the grip score was
            (_, step, kind, tide, threshold, failing, unix_ms, progress_s, change, slot, steps, rung,
             steady, n, *lengths) = head.unpack_from(data)  # fmt: skip
            grip = hold = scene = math.nan
        if steady not in _STEADY_VALUE:
            raise ValueError(f"trace entry has a bad gate code {steady}")
        off = head.size
        if len(data) != off + 4 * n + sum(lengths):
            raise ValueError("trace entry length does not match its header")
        sims = struct.unpack_from(f"<{n}f", data, off)
        off += 4 * n
        texts = []
        for length in lengths:
            texts.append(data[off : off + length].decode())
            off += length
        reason, detector, slot_name, event = texts
        return cls(
            step, TraceKind(kind), tide, threshold, bool(failing), sims, unix_ms, reason, detector,
            progress_s, change, slot, slot_name, steps, rung, event, _STEADY_VALUE[steady], grip, hold,
            scene,
        )  # fmt: skip

    @classmethod
    def from_json(cls, text: str | bytes) -> TraceEntry:
        fields = json.loads(text)
        step, kind, tide, threshold, failing, sims, unix_ms, reason = fields[:8]
        detector = fields[8] if len(fields) > 8 else ""  # entries written before the detector suite
        # Entries written before the operator view stop at the detector.
        progress_s, change, slot, slot_name, steps, rung, event = (
            fields[9:16] if len(fields) >= 16 else (None, None, -2, "", 0, 0, "")
        )
        steady = fields[16] if len(fields) > 16 else None  # entries written before the gate was kept
        grip = fields[17] if len(fields) > 17 else None  # ... and before the grip score was
        hold = fields[18] if len(fields) > 18 else None  # ... and before the hold score was
        scene = fields[19] if len(fields) > 19 else None  # ... and before the scene score was
        return cls(
            int(step),
            TraceKind(int(kind)),
            _unnum(tide),
            _unnum(threshold),
            bool(failing),
            tuple(_unnum(s) for s in sims),
            int(unix_ms),
            str(reason),
            str(detector),
            _unnum(progress_s),
            _unnum(change),
            int(slot),
            str(slot_name),
            int(steps),
            int(rung),
            str(event),
            None if steady is None else bool(steady),
            _unnum(grip),
            _unnum(hold),
            _unnum(scene),
        )


# The first byte of a binary trace entry: JSON entries (older records) start with "[".
_TRACE_MAGIC = 0xB4
# magic, step_index, kind, tide, threshold, failing, unix_ms, progress_s, change, grip, hold,
# scene, respawn_slot, respawn_steps, rung, the gate (0 closed, 1 open, 2 unknown), number of
# similarities, then the byte lengths of the four strings.
_TRACE_HEAD = struct.Struct("<BqBdd?qdddddiiiBHHHHH")
# Entries written before the scene score was kept: the same without it; before the hold score,
# without hold and scene; before the grip score, without any of the three (read, never written).
_TRACE_MAGIC_V3 = 0xB3
_TRACE_MAGIC_V2 = 0xB2
_TRACE_MAGIC_V1 = 0xB1
_TRACE_HEADS = {
    _TRACE_MAGIC: _TRACE_HEAD,
    _TRACE_MAGIC_V3: struct.Struct("<BqBdd?qddddiiiBHHHHH"),
    _TRACE_MAGIC_V2: struct.Struct("<BqBdd?qdddiiiBHHHHH"),
    _TRACE_MAGIC_V1: struct.Struct("<BqBdd?qddiiiBHHHHH"),
}
_STEADY_CODE: dict[bool | None, int] = {False: 0, True: 1, None: 2}
_STEADY_VALUE: dict[int, bool | None] = {v: k for k, v in _STEADY_CODE.items()}


def json_number(x: float) -> float | str | None:
    """A float for strict JSON: NaN -> null, +-inf -> "inf" / "-inf" (read back by `_unnum`)."""
    if math.isnan(x):
        return None
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def _unnum(x: float | str | None) -> float:
    return math.nan if x is None else float(x)


@dataclass(frozen=True, slots=True)
class StoredSession:
    """A session as read back from the store.

    version: bumped on every committed step (compare-and-set key); epoch: bumped whenever the
    core state is re-created (lost or stale state), so clients can drop older decisions.
    state: the core session's ``to_bytes`` blob; empty where the store does not hold state
    (the memory store: the live objects in the one process are the state).
    last_step: the client step_index of the last committed step, -1 before the first.
    """

    meta: SessionMeta
    version: int
    epoch: int
    state: bytes
    summary: SessionSummary
    last_step: int
    updated_unix_ms: int


class EventKind(enum.StrEnum):
    """Steps an operator wants to see: one structured log line each, kept with the history.

    alarm: a detector fired and the answer was to keep acting (monitor mode, the post-respawn
        cooldown, or no slot has peaked with no_peak_policy=act); a run of flagged steps is one.
    respawn: a respawn trajectory starts (target slot, ladder rung, trajectory length).
    fallback: the safeguard answered with less than its normal plan: a respawn to the start pose
        although the configured target is a checkpoint (the ladder ran out of valid slots), or a
        trajectory row served without a feature because inference failed mid-trajectory.
    hold: the first step of a hold (a run of HOLD decisions is one event, with the reason it began with).
    """

    ALARM = "alarm"
    RESPAWN = "respawn"
    FALLBACK = "fallback"
    HOLD = "hold"


class Label(enum.StrEnum):
    """An operator's verdict on a completed episode (calibration from the fleet uses successes)."""

    SUCCESS = "success"
    FAILURE = "failure"


def event_fields(entry: TraceEntry, session_id: str) -> dict[str, object]:
    """The structured fields of an event step, as logged and as the history lists them
    (non-finite numbers as null / "inf", so the dict is strict JSON)."""
    return {
        "event": entry.event,
        "session_id": session_id,
        "step": entry.step_index,
        "unix_ms": entry.unix_ms,
        "decision": entry.kind.name,
        "detector": entry.detector,
        "tide": json_number(entry.tide),
        "threshold": json_number(entry.threshold),
        "progress_s": json_number(entry.progress_s),
        "change_score": json_number(entry.change),
        "grip_score": json_number(entry.grip),
        "hold_score": json_number(entry.hold),
        "scene_score": json_number(entry.scene),
        "target_slot": entry.respawn_slot if entry.respawn_slot > -2 else None,
        "target_slot_name": entry.respawn_slot_name or None,
        "trajectory_steps": entry.respawn_steps or None,
        "rung": entry.rung if entry.respawn_slot > -2 else None,
        "reason": entry.reason,
    }


@dataclass(frozen=True, slots=True)
class HistoryRecord:
    """A completed session as the history keeps it: what it pinned, its final summary, when it
    closed, and the operator's label (None: not labelled yet). The trace is read separately."""

    meta: SessionMeta
    summary: SessionSummary
    epoch: int
    last_step: int
    closed_unix_ms: int
    label: Label | None = None
    labelled_unix_ms: int = 0

    @property
    def outcome(self) -> str:
        """The label, or "unlabelled"."""
        return "unlabelled" if self.label is None else self.label.value


@dataclass(frozen=True, slots=True)
class HistoryQuery:
    """A history filter; every criterion is optional and all given ones must hold.

    calibration: matches the pinned calibration's name or its sha-256 version. outcome: a
    `Label` value or "unlabelled". since/until: closing time bounds in unix ms (inclusive).
    """

    robot_id: str | None = None
    policy_id: str | None = None
    calibration: str | None = None
    outcome: str | None = None
    since_unix_ms: int | None = None
    until_unix_ms: int | None = None
    limit: int = 100

    def matches(self, rec: HistoryRecord) -> bool:
        m = rec.meta
        return (
            (self.robot_id is None or m.robot_id == self.robot_id)
            and (self.policy_id is None or m.policy_id == self.policy_id)
            and (self.calibration is None or self.calibration in (m.calibration.name, m.calibration.version))
            and (self.outcome is None or rec.outcome == self.outcome)
            and (self.since_unix_ms is None or rec.closed_unix_ms >= self.since_unix_ms)
            and (self.until_unix_ms is None or rec.closed_unix_ms <= self.until_unix_ms)
        )
