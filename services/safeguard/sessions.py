"""Session lifecycle and the per-step loop: the safeguard service's logic, free of protobuf types
except the observation it forwards to inference untouched.

Per step: validate, (call inference), run the core `SafeguardSession`, commit to the store with a
compare-and-set on the version, answer. The core is only ever advanced on a state the store
vouches for; a step that cannot be committed is answered HOLD (never ACT) and its in-process copy
is dropped, so the next step reloads what the store has.

Service-level HOLDs (inference missed the deadline or is down, the store is unreachable, lost or
stale state) leave the core state as it was: the robot held, so the plan did not advance either.

The store is trusted only as far as it agrees with what this process saw: a version older than
the last one this process committed or read (Redis restored from an older snapshot, a failover
that lost acknowledged writes) is a rollback, answered HOLD at a new epoch, and a step index this
process has already answered is never answered again with a fresh decision.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import time
import uuid
from collections.abc import Awaitable, Sequence
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from rewind.api.v1 import types_pb2
from rewind.conformal import Calibration
from rewind.policies.base import PolicySpec
from rewind.safeguard import Decision, DecisionKind, RespawnTarget, SafeguardConfig, SafeguardSession
from rewind.templates import CheckpointDB
from services.common.artifacts import ArtifactKind
from services.common.convert import ConversionError, decode_state
from services.safeguard.artifacts import (
    ArtifactInvalid,
    ArtifactNotFound,
    ArtifactResolver,
    ArtifactUnavailable,
)
from services.safeguard.inference_client import InferenceClient, InferenceError, InferenceFailure, Prediction
from services.safeguard.model import (
    EventKind,
    OverrideValue,
    SessionMeta,
    SessionMode,
    SessionSummary,
    StoredSession,
    TraceEntry,
    TraceKind,
    event_fields,
)
from services.safeguard.store import (
    Commit,
    SessionNotFound,
    SessionStore,
    StoreUnavailable,
    VersionConflict,
    now_unix_ms,
)

log = logging.getLogger(__name__)
F32 = npt.NDArray[np.float32]
_T = TypeVar("_T")


class ErrorKind(enum.Enum):
    INVALID_ARGUMENT = "INVALID_ARGUMENT"
    NOT_FOUND = "NOT_FOUND"
    FAILED_PRECONDITION = "FAILED_PRECONDITION"
    UNAVAILABLE = "UNAVAILABLE"
    ABORTED = "ABORTED"


class SessionError(Exception):
    """A request the safeguard refuses; ``kind`` maps to a gRPC status, state is unchanged."""

    def __init__(self, kind: ErrorKind, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message


@dataclass(frozen=True, slots=True)
class OpenRequest:
    robot_id: str
    policy_id: str
    checkpoint_db: str
    calibration: str
    overrides: tuple[tuple[str, OverrideValue], ...]
    mode: SessionMode


@dataclass(frozen=True, slots=True)
class StepResult:
    """A decision with the session's epoch and where the time went.

    chunk: (K, D) float32 and feature: (d,) float32 the policy returned this step (Step only;
        None when it was not queried), for clients that record episodes.
    """

    decision: Decision
    epoch: int
    inference_ms: float
    safeguard_us: int
    chunk: F32 | None = None
    feature: F32 | None = None


@dataclass(frozen=True, slots=True)
class Artifacts:
    calibration: Calibration
    db: CheckpointDB
    config: SafeguardConfig


class _Superseded(Exception):
    """Another replica committed this session since this process last read it (not an error: the
    step is redone once on the state the store holds)."""


class _Lock:
    """A session's asyncio lock and how many calls hold or wait for it (dropped at zero)."""

    __slots__ = ("lock", "users")

    def __init__(self) -> None:
        self.lock = asyncio.Lock()
        self.users = 0


class _SessionLock:
    """``async with``: a session's `_Lock`, created on first use and dropped by its last user.
    A class rather than an ``asynccontextmanager``: an async generator per step costs more than
    the lock itself on the 30 Hz path."""

    __slots__ = ("_entry", "_locks", "_session_id")

    def __init__(self, locks: dict[str, _Lock], session_id: str) -> None:
        self._locks = locks
        self._session_id = session_id
        entry = locks.get(session_id)
        if entry is None:
            entry = locks[session_id] = _Lock()
        entry.users += 1
        self._entry = entry

    async def __aenter__(self) -> None:
        try:
            await self._entry.lock.acquire()
        except BaseException:
            self._release_user()
            raise

    async def __aexit__(self, *exc: object) -> None:
        self._entry.lock.release()
        self._release_user()

    def _release_user(self) -> None:
        self._entry.users -= 1
        if self._entry.users == 0:
            del self._locks[self._session_id]


class _Live:
    """A session this process is serving: the core object and the store version it matches.

    version: the newest store version this process committed or read (the rollback check);
    answered: the newest client step index this process answered with a decision, committed or
    not (a HOLD while the store was unreachable counts: it was an answer).
    """

    __slots__ = (
        "answered",
        "artifacts",
        "core",
        "epoch",
        "last_failing",
        "last_hold",
        "last_step",
        "meta",
        "position_idx",
        "stale",
        "summary",
        "used",
        "version",
    )

    def __init__(
        self, meta: SessionMeta, core: SafeguardSession, artifacts: Artifacts, rec: StoredSession
    ) -> None:
        self.meta = meta
        self.core = core
        self.artifacts = artifacts
        self.version = rec.version
        self.epoch = rec.epoch
        self.summary = rec.summary
        self.last_step = rec.last_step
        self.position_idx: npt.NDArray[np.intp] | None = None
        # Set when a commit could not be confirmed: the core may be ahead of the store.
        self.stale = False
        self.answered = rec.last_step
        self.used = time.monotonic()
        # The reason the hold in progress began with (None: not holding): a hold is one event.
        self.last_hold: str | None = None
        # Whether the last committed step was flagged: a run of flagged steps is one alarm event.
        self.last_failing = False

    def refresh(self, core: SafeguardSession, rec: StoredSession) -> None:
        self.core = core
        self.version = rec.version
        self.epoch = rec.epoch
        self.summary = rec.summary
        self.last_step = rec.last_step
        self.answered = max(self.answered, rec.last_step)
        self.stale = False


# A dict lookup, not an Enum(value) call: this runs on every 30 Hz step.
_TRACE_KINDS = {DecisionKind(k.value): k for k in TraceKind}


def _kind(kind: DecisionKind) -> TraceKind:
    return _TRACE_KINDS[kind]


class SessionManager:
    """Opens, steps and closes sessions; one per safeguard process."""

    def __init__(
        self,
        store: SessionStore,
        artifacts: ArtifactResolver,
        inference: InferenceClient | None,
        *,
        default_deadline_ms: int = 33,
        max_deadline_ms: int = 2_000,
        idle_evict_s: float = 3600.0,
    ) -> None:
        self.store = store
        self.artifacts = artifacts
        self.inference = inference
        self._live: dict[str, _Live] = {}
        self._locks: dict[str, _Lock] = {}
        self._default_deadline_ms = default_deadline_ms
        self._max_deadline_ms = max_deadline_ms
        # A session idle this long is forgotten here (its store record expires with the same TTL);
        # a later step reloads it from the store if it is still there.
        self._idle_evict_s = idle_evict_s
        self._next_sweep = time.monotonic() + min(idle_evict_s, 30.0)

    # --- open / get / close -------------------------------------------------------------------
    async def open(self, req: OpenRequest) -> tuple[SessionMeta, int]:
        if not req.robot_id:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, "robot_id must be non-empty")
        keys = [k for k, _ in req.overrides]
        if len(set(keys)) != len(keys):
            raise SessionError(ErrorKind.INVALID_ARGUMENT, f"duplicate config override keys in {keys}")
        spec = await self._spec(req.policy_id) if self.inference is not None else None
        try:
            db_pin = await self.artifacts.resolve(ArtifactKind.CHECKPOINT_DB, req.checkpoint_db)
            cal_pin = await self.artifacts.resolve(ArtifactKind.CALIBRATION, req.calibration)
            db = await self.artifacts.checkpoint_db(db_pin)
            cal = await self.artifacts.calibration(cal_pin)
        except ValueError as exc:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, f"bad artifact reference: {exc}") from None
        except ArtifactNotFound as exc:
            raise SessionError(ErrorKind.NOT_FOUND, str(exc)) from None
        except ArtifactUnavailable as exc:
            raise SessionError(ErrorKind.UNAVAILABLE, str(exc)) from None
        except ArtifactInvalid as exc:
            raise SessionError(ErrorKind.FAILED_PRECONDITION, str(exc)) from None
        digest = spec.digest if spec is not None else cal.policy_digest
        self._check_compatible(spec, digest, db, cal)
        overrides = req.overrides
        if spec is not None and "control_hz" not in keys:
            # Pinned in the session record so a restart rebuilds the same config without the spec.
            overrides = (("control_hz", float(spec.control_hz)), *overrides)
        meta = SessionMeta(
            session_id=uuid.uuid4().hex,
            robot_id=req.robot_id,
            policy_id=spec.policy_id if spec is not None else req.policy_id,
            policy_digest=digest,
            checkpoint_db=db_pin,
            calibration=cal_pin,
            mode=req.mode,
            overrides=overrides,
            created_unix_ms=now_unix_ms(),
            slot_names=tuple(db.slot_names),
            detectors=tuple((e.detector.value, e.threshold) for e in cal.detectors.entries)
            if cal.detectors is not None
            else (("tide", cal.threshold),),
        )
        artifacts = self._artifacts(meta, db, cal)
        core = self._new_core(meta, artifacts)
        state = core.to_bytes() if self.store.holds_state else b""
        rec = await self._store(self.store.create(meta, state))
        self._sweep()
        live = _Live(meta, core, artifacts, rec)
        if spec is not None:
            live.position_idx = np.asarray(spec.position_indices, dtype=np.intp)
        self._live[meta.session_id] = live
        log.info("session opened", extra={"session_id": meta.session_id, "robot_id": meta.robot_id})
        return meta, rec.epoch

    @staticmethod
    def _check_compatible(spec: PolicySpec | None, digest: str, db: CheckpointDB, cal: Calibration) -> None:
        problems = []
        if cal.policy_digest != digest:
            problems.append(
                f"calibration was made for policy {cal.policy_digest[:12]}, session uses {digest[:12]}"
            )
        if db.policy_digest != digest:
            problems.append(
                f"checkpoint DB was built for policy {db.policy_digest[:12]}, session uses {digest[:12]}"
            )
        if spec is not None:
            if db.feature_dim != spec.feature_dim:
                problems.append(
                    f"checkpoint DB feature_dim {db.feature_dim} != policy feature_dim {spec.feature_dim}"
                )
            if cal.chunk_size != spec.chunk_size:
                problems.append(
                    f"calibration chunk_size {cal.chunk_size} != policy chunk_size {spec.chunk_size}"
                )
            if cal.action_dim != spec.action_size:
                problems.append(
                    f"calibration action_dim {cal.action_dim} != policy action_dim {spec.action_size}"
                )
        if problems:
            raise SessionError(ErrorKind.FAILED_PRECONDITION, "; ".join(problems))

    @staticmethod
    def _artifacts(meta: SessionMeta, db: CheckpointDB, cal: Calibration) -> Artifacts:
        try:
            overrides = dict(meta.overrides)
            if "intervene" in overrides:
                # One source of truth for whether a session may move the arm on its own: the mode.
                raise ValueError("intervene is set by the session mode (SESSION_MODE_MONITOR observes only)")
            preset = str(overrides.pop("preset", "default")).strip().lower()
            if preset not in ("default", "paper"):
                raise ValueError(f"preset must be 'default' or 'paper', got {preset!r}")
            base = SafeguardConfig.paper() if preset == "paper" else SafeguardConfig()
            config = base.with_overrides(overrides)
        except (ValueError, TypeError) as exc:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, f"config_overrides: {exc}") from None
        return Artifacts(cal, db, config)

    @staticmethod
    def _new_core(meta: SessionMeta, artifacts: Artifacts) -> SafeguardSession:
        config = artifacts.config
        if meta.mode is SessionMode.MONITOR:
            # Monitor mode observes only: the core tracks the slots and scores every detector as a
            # guarded session does, and always acts.
            config = replace(config, intervene=False)
        try:
            return SafeguardSession(config, artifacts.calibration, artifacts.db)
        except ValueError as exc:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, f"session configuration: {exc}") from None

    def scene_frame(self, session_id: str) -> str:
        """The frame the session's calibration scores scenes in ("" when it reads none, or when
        the session is not live here)."""
        live = self._live.get(session_id)
        dets = None if live is None else live.artifacts.calibration.detectors
        return "" if dets is None else dets.scene_frame

    async def policy_spec(self, meta: SessionMeta) -> PolicySpec | None:
        """The spec of the policy ``meta`` steps (cached), None without an inference service."""
        return await self._spec(meta.policy_id) if self.inference is not None else None

    async def get(self, session_id: str) -> StoredSession:
        try:
            return await self._store(self.store.load(session_id))
        except SessionNotFound:
            raise SessionError(ErrorKind.NOT_FOUND, f"no session {session_id!r}") from None

    async def close(self, session_id: str) -> SessionSummary:
        try:
            rec = await self._store(self.store.archive(session_id))
        except SessionNotFound:
            raise SessionError(ErrorKind.NOT_FOUND, f"no session {session_id!r}") from None
        self._live.pop(session_id, None)
        log.info("session closed", extra={"session_id": session_id, "steps": rec.summary.steps})
        return rec.summary

    async def aclose(self) -> None:
        await self.store.close()
        await self.artifacts.close()
        if self.inference is not None:
            await self.inference.close()

    # --- helpers ----------------------------------------------------------------------------
    def _sweep(self) -> None:
        """Forget sessions idle past ``idle_evict_s`` (abandoned: the store expires them too)."""
        now = time.monotonic()
        if now < self._next_sweep:
            return
        self._next_sweep = now + min(self._idle_evict_s, 30.0)
        horizon = now - self._idle_evict_s
        for sid in [sid for sid, live in self._live.items() if live.used < horizon]:
            if sid not in self._locks:  # a call in flight keeps its session
                del self._live[sid]

    async def _store(self, coro: Awaitable[_T]) -> _T:
        try:
            return await coro
        except StoreUnavailable as exc:
            raise SessionError(ErrorKind.UNAVAILABLE, f"session store unavailable: {exc}") from None

    async def _spec(self, policy_id: str) -> PolicySpec:
        assert self.inference is not None
        try:
            return await self.inference.policy_spec(policy_id)
        except InferenceError as exc:
            kind = ErrorKind.NOT_FOUND if exc.failure is InferenceFailure.NOT_FOUND else ErrorKind.UNAVAILABLE
            raise SessionError(kind, str(exc)) from None

    async def _acquire(self, session_id: str) -> tuple[_Live, str | None]:
        """The live session (the core restored from the store when needed) and, when it must
        HOLD without stepping (the store cannot be reached, lost or rolled-back state), why."""
        live = self._live.get(session_id)
        if live is not None and not live.stale:
            live.used = time.monotonic()
            return live, None
        if not session_id:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, "session_id must be non-empty")
        try:
            rec = await self.store.load(session_id)
        except SessionNotFound:
            if live is not None:
                # This process answered for the session and the store no longer has it.
                log.error("session state lost from the store", extra={"session_id": session_id})
                return live, "session state lost from the store; reopen the session"
            raise SessionError(ErrorKind.NOT_FOUND, f"no session {session_id!r}") from None
        except StoreUnavailable as exc:
            if live is None:
                raise SessionError(ErrorKind.UNAVAILABLE, f"session store unavailable: {exc}") from None
            return live, f"UNAVAILABLE: session store unreachable ({exc})"
        if live is not None and rec.version < live.version:
            # The store went back in time while this process could not commit (Redis restored
            # from an older snapshot): never continue from that state, nor re-answer a step.
            return await self._recreate(live, rec.version, rec.epoch)
        if not rec.state:
            raise SessionError(
                ErrorKind.NOT_FOUND, f"session {session_id!r} has no state this process can resume"
            )
        meta = rec.meta
        if live is not None:
            artifacts = live.artifacts
        else:
            try:
                db = await self.artifacts.checkpoint_db(meta.checkpoint_db)
                cal = await self.artifacts.calibration(meta.calibration)
            except (ArtifactNotFound, ArtifactInvalid) as exc:
                raise SessionError(ErrorKind.FAILED_PRECONDITION, f"pinned artifact: {exc}") from None
            except ArtifactUnavailable as exc:
                raise SessionError(ErrorKind.UNAVAILABLE, str(exc)) from None
            artifacts = self._artifacts(meta, db, cal)
        core = self._new_core(meta, artifacts)
        try:
            core.load_bytes(rec.state)
        except ValueError as exc:
            raise SessionError(
                ErrorKind.FAILED_PRECONDITION, f"stored session state unusable: {exc}"
            ) from None
        if live is not None:
            live.refresh(core, rec)
            return live, None
        self._sweep()
        return self._live.setdefault(session_id, _Live(meta, core, artifacts, rec)), None

    def _deadline_s(self, deadline_ms: int) -> float:
        ms = deadline_ms or self._default_deadline_ms
        if ms > self._max_deadline_ms:
            raise SessionError(
                ErrorKind.INVALID_ARGUMENT, f"deadline_ms {ms} exceeds the limit of {self._max_deadline_ms}"
            )
        return ms / 1000.0

    # --- the step ---------------------------------------------------------------------------
    async def step(
        self, session_id: str, observation: types_pb2.Observation, deadline_ms: int, scene: F32 | None = None
    ) -> StepResult:
        """Step with inference: observation in, decision out (HOLD past the deadline). scene:
        the step's optional (3P,) scene (`SafeguardSession.step`; read with scene_match_m and by a
        scene detector)."""
        t0 = time.perf_counter()
        if self.inference is None:
            raise SessionError(
                ErrorKind.FAILED_PRECONDITION, "this safeguard has no inference service (use Evaluate)"
            )
        budget = self._deadline_s(deadline_ms)
        if observation.step_index < 0:
            raise SessionError(
                ErrorKind.INVALID_ARGUMENT,
                f"observation.step_index must be >= 0, got {observation.step_index}",
            )
        async with self._session_lock(session_id):
            preds: list[Prediction] = []  # the first attempt's inference, reused by a redo
            try:
                return await self._step(session_id, observation, budget, t0, preds, scene)
            except _Superseded:
                return await self._redo(
                    session_id, self._step(session_id, observation, budget, t0, preds, scene)
                )

    async def _redo(self, session_id: str, attempt: Awaitable[StepResult]) -> StepResult:
        """Redo a step once on the state another replica committed (the same decision one
        replica would have made); a second loss in a row is a real race, refused."""
        live = self._live.get(session_id)
        if live is not None:
            live.stale = True
        try:
            return await attempt
        except _Superseded:
            raise SessionError(
                ErrorKind.ABORTED,
                f"session {session_id} is being advanced by another replica at the same time; "
                "send one robot's steps one at a time",
            ) from None

    async def _step(
        self,
        session_id: str,
        observation: types_pb2.Observation,
        budget: float,
        t0: float,
        preds: list[Prediction],
        scene: F32 | None,
    ) -> StepResult:
        assert self.inference is not None
        live, held = await self._acquire(session_id)
        spec = await self._spec(live.meta.policy_id)
        if live.position_idx is None:
            live.position_idx = np.asarray(spec.position_indices, dtype=np.intp)
        try:
            state = decode_state(observation, spec)
        except ConversionError as exc:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, str(exc)) from None
        position: F32 = state[live.position_idx]
        step_index = observation.step_index
        if held is not None:
            return self._answer(
                live, step_index, self._result(live, self._hold(live, position, held), t0, 0.0)
            )
        self._check_order(live, step_index)
        inference_ms = 0.0
        chunk = feature = None
        needs_chunk = live.core.needs_chunk
        if needs_chunk or live.core.wants_feature:  # features during trajectories too
            remaining = budget - (time.perf_counter() - t0)
            try:
                if preds:
                    pred = preds[0]
                else:
                    if remaining <= 0:
                        raise InferenceError(InferenceFailure.DEADLINE, "no time left for inference")
                    t_inf = time.perf_counter()
                    pred = await self.inference.predict(spec, observation, timeout_s=remaining)
                    inference_ms = (time.perf_counter() - t_inf) * 1000.0
                    preds.append(pred)
            except InferenceError as exc:
                if exc.failure is InferenceFailure.INVALID_ARGUMENT:
                    raise SessionError(ErrorKind.INVALID_ARGUMENT, exc.message) from None
                if not needs_chunk:
                    # Mid-trajectory the feature only feeds the tracker: the planned row
                    # does not depend on it, so the trajectory goes on without it.
                    return await self._advance(
                    live, None, None, position, step_index, t0, inference_ms, scene,
                    fallback=f"trajectory row without a feature: {exc}",
                )  # fmt: skip
                return await self._service_hold(live, position, step_index, str(exc), t0, inference_ms)
            if pred.policy_digest != live.meta.policy_digest:
                return await self._service_hold(
                    live, position, step_index,
                    f"FAILED_PRECONDITION: inference now serves policy {pred.policy_digest[:12]}, "
                    f"the session pinned {live.meta.policy_digest[:12]}", t0, inference_ms,
                )  # fmt: skip
            chunk, feature = pred.chunk, pred.feature
        return await self._advance(
            live, chunk, feature, position, step_index, t0, inference_ms, scene, with_prediction=True
        )

    async def evaluate(
        self,
        session_id: str,
        step_index: int,
        chunk: F32,
        feature: F32,
        proprio: F32,
        scene: F32 | None = None,
    ) -> StepResult:
        """Bring-your-own-policy step: chunk (K, D), feature (d,), proprio (D,) float32, validated
        here; scene: the optional (3P,) scene (`SafeguardSession.step`; read with scene_match_m and by
        a scene detector)."""
        t0 = time.perf_counter()
        if step_index < 0:
            raise SessionError(ErrorKind.INVALID_ARGUMENT, f"step_index must be >= 0, got {step_index}")
        async with self._session_lock(session_id):
            try:
                return await self._evaluate(session_id, step_index, chunk, feature, proprio, scene, t0)
            except _Superseded:
                return await self._redo(
                    session_id, self._evaluate(session_id, step_index, chunk, feature, proprio, scene, t0)
                )

    async def _evaluate(
        self,
        session_id: str,
        step_index: int,
        chunk: F32,
        feature: F32,
        proprio: F32,
        scene: F32 | None,
        t0: float,
    ) -> StepResult:
        live, held = await self._acquire(session_id)
        a = live.artifacts
        k, d, fd = a.calibration.chunk_size, a.calibration.action_dim, a.db.feature_dim
        for name, arr, want in (
            ("chunk", chunk, (k, d)),
            ("feature", feature, (fd,)),
            ("proprio", proprio, (d,)),
        ):
            if arr.shape != want:
                raise SessionError(
                    ErrorKind.INVALID_ARGUMENT, f"{name}: expected shape {want}, got {arr.shape}"
                )
        if held is not None:
            return self._answer(
                live, step_index, self._result(live, self._hold(live, proprio, held), t0, 0.0)
            )
        self._check_order(live, step_index)
        return await self._advance(live, chunk, feature, proprio, step_index, t0, 0.0, scene)

    async def evaluate_batch(
        self,
        session_ids: Sequence[str],
        step_indices: Sequence[int],
        chunks: F32,
        features: F32,
        proprios: F32,
        scenes: F32 | None = None,
    ) -> list[StepResult | Exception]:
        """Many sessions' `evaluate` in one call (EvaluateBatch): item i is session_ids[i] at
        step_indices[i] with chunks[i] (K, D), features[i] (d,), proprios[i] (D,) and, when
        ``scenes`` (N, 3P) is given, the scene scenes[i].

        Each item is answered on its own: a failed item's entry is its exception (a
        `SessionError` for a refused input, as the item's own Evaluate would raise) and leaves its
        session unchanged; the other items are evaluated. The arrays may hold non-finite values:
        an item with one is refused here, not the batch. A session may appear once per batch.
        With a store that pipelines its commits (Redis) the items run concurrently, so that their
        commits share one round trip; otherwise one after another (there is nothing to overlap).
        """
        n = len(session_ids)
        if not (len(step_indices) == chunks.shape[0] == features.shape[0] == proprios.shape[0] == n) or (
            scenes is not None and scenes.shape[0] != n
        ):
            raise SessionError(
                ErrorKind.INVALID_ARGUMENT, "a batch's ids, step indices and tensors must agree in length"
            )
        if n == 0:
            return []
        # A finite float64 sum of float32 values proves every value finite (as decode_tensor).
        finite = np.isfinite(np.add.reduce(chunks.reshape(n, -1), axis=1, dtype=np.float64))
        finite &= np.isfinite(np.add.reduce(features.reshape(n, -1), axis=1, dtype=np.float64))
        finite &= np.isfinite(np.add.reduce(proprios.reshape(n, -1), axis=1, dtype=np.float64))
        if scenes is not None:
            finite &= np.isfinite(np.add.reduce(scenes.reshape(n, -1), axis=1, dtype=np.float64))
        out: list[StepResult | Exception | None] = [None] * n
        first: dict[str, int] = {}
        todo: list[int] = []
        for i in range(n):
            sid = session_ids[i]
            j = first.setdefault(sid, i)
            if j != i:
                out[i] = SessionError(
                    ErrorKind.INVALID_ARGUMENT,
                    f"session {sid!r} appears twice in the batch (items {j} and {i})",
                )
            elif not finite[i]:
                out[i] = SessionError(
                    ErrorKind.INVALID_ARGUMENT,
                    f"item {i}: chunk, feature, proprio or scene contains NaN or Inf",
                )
            else:
                todo.append(i)
        if self.store.pipelines_commits:
            done = await asyncio.gather(
                *(
                    self._batch_item(
                        session_ids[i],
                        step_indices[i],
                        chunks[i],
                        features[i],
                        proprios[i],
                        None if scenes is None else scenes[i],
                    )
                    for i in todo
                )
            )
            for i, r in zip(todo, done, strict=True):
                out[i] = r
        else:
            for i in todo:
                out[i] = await self._batch_item(
                    session_ids[i], step_indices[i], chunks[i], features[i], proprios[i],
                    None if scenes is None else scenes[i],
                )  # fmt: skip
        return out  # type: ignore[return-value]  # every entry is set above

    async def _batch_item(
        self, session_id: str, step_index: int, chunk: F32, feature: F32, proprio: F32, scene: F32 | None
    ) -> StepResult | Exception:
        try:
            return await self.evaluate(session_id, step_index, chunk, feature, proprio, scene)
        except Exception as exc:  # the item's answer; a bug is logged where it is mapped to a status
            return exc

    def _session_lock(self, session_id: str) -> _SessionLock:
        """Serializes the calls of one session within this process (replicas race via the CAS).
        The lock lives only while a call holds or awaits it, so unknown ids leave nothing."""
        return _SessionLock(self._locks, session_id)

    @staticmethod
    def _answer(live: _Live, step_index: int, result: StepResult) -> StepResult:
        live.answered = max(live.answered, step_index)
        return result

    @staticmethod
    def _result(live: _Live, decision: Decision, t0: float, inference_ms: float) -> StepResult:
        return StepResult(
            decision, live.epoch, inference_ms, int((time.perf_counter() - t0) * 1e6 - inference_ms * 1e3)
        )

    @staticmethod
    def _check_order(live: _Live, step_index: int) -> None:
        last = max(live.last_step, live.answered)
        if step_index <= last:
            raise SessionError(
                ErrorKind.ABORTED,
                f"step_index {step_index} is not after the last answered step {last} "
                "(a retried, duplicated or reordered step)",
            )

    async def _advance(
        self,
        live: _Live,
        chunk: F32 | None,
        feature: F32 | None,
        position: F32,
        step_index: int,
        t0: float,
        inference_ms: float,
        scene: F32 | None = None,
        *,
        fallback: str = "",
        with_prediction: bool = False,
    ) -> StepResult:
        """Step the core, commit, answer; ``with_prediction``: the result carries the chunk and
        feature (Step: for clients that record episodes)."""
        try:
            decision = live.core.step(chunk, feature, position, scene)
        except (ValueError, TypeError) as exc:
            # The core validates before it mutates: the session is unchanged.
            raise SessionError(ErrorKind.INVALID_ARGUMENT, str(exc)) from None
        summary = live.summary.after(
            failing=decision.failing,
            respawn=decision.respawn is not None,
            hold=decision.kind is DecisionKind.HOLD,
            tide=decision.tide,
        )
        state = live.core.to_bytes() if self.store.holds_state else None
        hold = await self._commit(live, state, summary, step_index, decision, position, fallback)
        if hold is not None:
            decision = hold
            live = self._live.get(live.meta.session_id, live)  # re-created at a new epoch
        result = self._result(live, decision, t0, inference_ms)
        if with_prediction:
            result = StepResult(
                result.decision, result.epoch, result.inference_ms, result.safeguard_us, chunk, feature
            )
        return self._answer(live, step_index, result)

    async def _service_hold(
        self, live: _Live, position: F32, step_index: int, reason: str, t0: float, inference_ms: float
    ) -> StepResult:
        decision = self._hold(live, position, reason)
        summary = live.summary.after(failing=False, respawn=False, hold=True, tide=math.nan)
        override = await self._commit(live, None, summary, step_index, decision, position)
        if override is not None:
            live = self._live.get(live.meta.session_id, live)
        return self._answer(live, step_index, self._result(live, override or decision, t0, inference_ms))

    @staticmethod
    def _hold(live: _Live, position: F32, reason: str) -> Decision:
        n = live.artifacts.db.n_slots
        return Decision(
            kind=DecisionKind.HOLD,
            action=np.array(position, dtype=np.float32),
            tide=math.nan,
            threshold=live.artifacts.calibration.threshold_at(live.core.step_index),
            failing=False,
            similarities=np.full(n, np.nan, dtype=np.float32),
            step_index=live.core.step_index,
            reason=reason,
        )

    async def _commit(
        self,
        live: _Live,
        state: bytes | None,
        summary: SessionSummary,
        step_index: int,
        decision: Decision,
        position: F32,
        fallback: str = "",
    ) -> Decision | None:
        """Commit one step; on failure returns the HOLD to answer instead (None: committed)."""
        sid = live.meta.session_id
        plan = decision.respawn
        trace = TraceEntry(
            step_index=step_index,
            kind=_kind(decision.kind),
            tide=decision.tide,
            threshold=decision.threshold,
            failing=decision.failing,
            similarities=tuple(decision.similarities.tolist()),
            unix_ms=now_unix_ms(),
            reason=decision.reason if not fallback else f"{decision.reason}; {fallback}".lstrip("; "),
            detector=decision.detector,
            progress_s=decision.progress_s,
            change=decision.change,
            respawn_slot=-2 if plan is None else plan.slot_index,
            respawn_slot_name="" if plan is None else plan.slot_name,
            respawn_steps=0 if plan is None else int(plan.trajectory.shape[0]),
            rung=live.core.ladder_rung if plan is not None else 0,
            event=self._event(live, decision, fallback),
            steady=decision.steady,
            grip=decision.grip,
            hold=decision.hold,
            scene=decision.scene,
        )
        commit = Commit(live.version, live.epoch, state, summary, step_index, trace)
        try:
            live.version = await self.store.commit(sid, commit)
        except StoreUnavailable as exc:
            # The core may have advanced past what the store holds: reload it before the next step.
            live.stale = True
            log.warning("store unavailable; holding", extra={"session_id": sid, "error": str(exc)})
            return self._hold(live, position, f"UNAVAILABLE: session store unreachable ({exc})")
        except VersionConflict as conflict:
            return await self._on_conflict(live, conflict, position)
        live.summary = summary
        live.last_step = step_index
        live.last_failing = decision.failing
        if decision.kind is not DecisionKind.HOLD:
            live.last_hold = None
        elif live.last_hold is None:
            live.last_hold = decision.reason
        if trace.event:
            self._log_event(live, trace)
        return None

    @staticmethod
    def _event(live: _Live, decision: Decision, fallback: str) -> str:
        """Which `EventKind` this step is ("" for none); see `EventKind` for the definitions."""
        plan = decision.respawn
        if plan is not None:
            to_start = (
                plan.slot_index == -1 and live.artifacts.config.respawn_target is not RespawnTarget.START
            )
            return EventKind.FALLBACK.value if to_start else EventKind.RESPAWN.value
        if decision.kind is DecisionKind.HOLD:
            return EventKind.HOLD.value if live.last_hold is None else ""
        if fallback:
            return EventKind.FALLBACK.value
        return EventKind.ALARM.value if decision.failing and not live.last_failing else ""

    @staticmethod
    def _log_event(live: _Live, entry: TraceEntry) -> None:
        """One structured line per event: the session, step, detector, scores, the thresholds
        they met (TIDE's in force this step; the suite's calibrated ones, before stage scales),
        and the respawn target."""
        fields = event_fields(entry, live.meta.session_id)
        thresholds: dict[str, float | str | None] = {"tide": fields["threshold"]}  # type: ignore[dict-item]
        suite = live.artifacts.calibration.detectors
        if suite is not None:
            for e in suite.entries:
                thresholds[e.detector.value] = e.threshold if math.isfinite(e.threshold) else "inf"
        fields["thresholds"] = thresholds
        fields["robot_id"] = live.meta.robot_id
        log.info("safeguard %s", entry.event, extra=fields)

    async def _on_conflict(self, live: _Live, conflict: VersionConflict, position: F32) -> Decision:
        sid = live.meta.session_id
        if conflict.found is None:
            log.error("session state lost from the store", extra={"session_id": sid})
            live.stale = True
            return self._hold(live, position, "session state lost from the store; reopen the session")
        if conflict.found > conflict.expected:
            # Another replica stepped the session: this core is behind. The caller redoes the
            # step on the store's state (`_redo`); nothing was committed here.
            live.stale = True
            raise _Superseded()
        # The store went back in time (a failover lost acknowledged writes): that state is stale
        # and must not be acted on.
        renewed, reason = await self._recreate(live, conflict.found, live.epoch)
        return self._hold(renewed, position, reason)

    async def _recreate(self, live: _Live, found: int, store_epoch: int) -> tuple[_Live, str]:
        """The store holds version ``found``, older than ``live.version`` this process saw: start
        a fresh core at a new epoch (clients drop older epochs and re-open), keeping the newest
        step this process answered so that none is answered again. Returns the live session to
        answer from and the HOLD reason."""
        sid = live.meta.session_id
        fresh = self._new_core(live.meta, live.artifacts)
        epoch = max(live.epoch, store_epoch) + 1
        last = max(live.last_step, live.answered)
        state = fresh.to_bytes() if self.store.holds_state else None
        recreate = Commit(found, epoch, state, live.summary, last, None)
        try:
            version = await self.store.commit(sid, recreate)
        except (StoreUnavailable, VersionConflict) as exc:
            live.stale = True
            return live, f"UNAVAILABLE: stale session state, re-creation failed ({exc})"
        rec = StoredSession(live.meta, version, epoch, b"", live.summary, last, now_unix_ms())
        renewed = _Live(live.meta, fresh, live.artifacts, rec)
        renewed.position_idx = live.position_idx
        self._live[sid] = renewed
        log.error("stale session state detected; re-created", extra={"session_id": sid, "epoch": epoch})
        return renewed, (
            f"stale session state detected (store version {found} < {live.version}, the store went "
            f"back in time); state re-created at epoch {epoch}"
        )
