"""Domain records of a safeguard session as the store keeps them (no protobuf, no numpy state).

The core state itself (`rewind.safeguard.SafeguardSession`) travels as its own ``to_bytes`` blob;
these records are the metadata around it: what the session pinned at open, its running summary,
and the per-step trace the sessions view plots.
"""

from __future__ import annotations

import enum
import json
import math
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

    def to_json(self) -> str:
        return json.dumps(
            [
                self.step_index,
                int(self.kind),
                _num(self.tide),
                _num(self.threshold),
                self.failing,
                [_num(round(s, 5)) for s in self.similarities],
                self.unix_ms,
                self.reason,
                self.detector,
            ],
            separators=(",", ":"),
            allow_nan=False,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> TraceEntry:
        fields = json.loads(text)
        step, kind, tide, threshold, failing, sims, unix_ms, reason = fields[:8]
        detector = fields[8] if len(fields) > 8 else ""  # entries written before the detector suite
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
        )


def _num(x: float) -> float | str | None:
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
