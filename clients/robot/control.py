"""The 30 Hz control loop: feedback -> observation -> decision (with a deadline) -> actuation.

The loop knows nothing about gRPC: it takes a ``decide(observation, deadline_s)`` callable, runs
it on a worker thread and waits at most ``deadline_s`` for it. Every way of not getting a usable
decision ends the same way: the arm holds its measured position, and the tick says why.

Hold (command the measured joints) happens when
- the decision misses its deadline, or the previous one is still running (its late result is
  discarded: it was made for an observation that is now stale);
- ``decide`` raises (a lost connection) or returns None;
- the decision's ``step_index`` or ``session_epoch`` is not the one this tick asked for;
- the decision is malformed (wrong action size, non-finite values) or says HOLD;
- any arm's feedback is older than ``feedback_timeout_ms``, or an arm reports a disabled motor
  or an error code (no observation is sent then: the policy must not act on a stale or faulty
  state; motors are never re-enabled automatically);
- the loop reads object state from a tracker (``objects``) and has no estimate younger than its
  ``max_age_ms`` (no observation is sent either: not where the objects used to be);
- a respawn trajectory row is farther than ``respawn_tolerance_rad`` from the measured joints.
The motors are never disabled (that drops the arm). The emergency stop is a separate, latched path.

Respawn: a RESPAWN decision's trajectory is executed one row per tick. Meanwhile the loop keeps
calling ``decide`` every tick (the safeguard's step index and TIDE history advance with the
robot) but ignores ACT actions until the trajectory is done. A newer RESPAWN replaces the
remaining rows (it was planned from a fresher pose); HOLD, a missed deadline, a lost connection
or any other hold condition *aborts* the trajectory: a plan is never resumed after the
supervision that vouched for it went away.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from clients.robot.config import ControlConfig
from clients.robot.mapping import ObservationLayout
from clients.robot.piper import ARM_ACTION_DIM, ArmCommand, ArmError, ArmFeedback, EmergencyStopped, PiperArm
from rewind.observation import ImageArray, Observation

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float32]


class DecisionKind(enum.Enum):
    ACT = "act"
    RESPAWN = "respawn"
    HOLD = "hold"


@dataclass(frozen=True, slots=True)
class Decision:
    """A safeguard decision in client terms (the gRPC adapter converts the wire message).

    action: (D,) float32, D = 7 x arms, for ACT (and, advisory only, for HOLD).
    trajectory: (N, D) float32, N >= 1, for RESPAWN.
    chunk: (K, D) float32 and feature: (d,) float32 the policy returned this step, when the
        client asked for them (recording) and the policy was queried; None otherwise.
    """

    kind: DecisionKind
    step_index: int
    session_epoch: int
    action: FloatArray | None = None
    trajectory: FloatArray | None = None
    reason: str = ""
    chunk: FloatArray | None = None
    feature: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.kind is DecisionKind.ACT and self.action is None:
            raise ValueError("an ACT decision needs an action")
        if self.kind is DecisionKind.RESPAWN and (self.trajectory is None or self.trajectory.ndim != 2):
            raise ValueError("a RESPAWN decision needs an (N, D) trajectory")
        if self.action is not None and self.action.ndim != 1:
            raise ValueError(f"action must be 1-D, got shape {self.action.shape}")


class Decider(Protocol):
    """Returns the decision for ``observation`` within ``deadline_s``, None if it has none."""

    def __call__(self, observation: Observation, deadline_s: float) -> Decision | None: ...


class Camera(Protocol):
    name: str

    def latest(self) -> ImageArray | None: ...


class ObjectSource(Protocol):
    """The tracker's newest estimate (`clients.robot.objects.ObjectStateReceiver`)."""

    max_age_s: float

    def latest(self, now: float | None = None) -> FloatArray | None: ...

    def age_s(self, now: float | None = None) -> float | None: ...


class Outcome(enum.Enum):
    ACT = "act"
    RESPAWN = "respawn"
    HOLD = "hold"
    EMERGENCY_STOP = "emergency_stop"


class HoldReason(enum.Enum):
    FEEDBACK_LOST = "feedback_lost"
    ARM_FAULT = "arm_fault"
    DEADLINE_MISSED = "deadline_missed"
    DECIDER_BUSY = "decider_busy"
    DECIDER_ERROR = "decider_error"
    NO_DECISION = "no_decision"
    STALE_DECISION = "stale_decision"
    INVALID_DECISION = "invalid_decision"
    OBJECTS_LOST = "objects_lost"
    SAFEGUARD_HOLD = "safeguard_hold"
    RESPAWN_REJECTED = "respawn_rejected"
    COMMAND_FAILED = "command_failed"


@dataclass(frozen=True, slots=True)
class TickReport:
    """What one tick did. ``commands`` are the per-arm targets actually sent (empty if none could be);
    ``observation`` the one the tick sent and ``decision`` the one it received in time (None: none,
    or the tick sent no observation)."""

    tick: int
    step_index: int | None
    outcome: Outcome
    hold_reason: HoldReason | None = None
    detail: str = ""
    commands: tuple[ArmCommand, ...] = ()
    feedback: tuple[ArmFeedback, ...] = ()
    decision: Decision | None = None
    observation: Observation | None = None


@dataclass(slots=True)
class LoopStats:
    ticks: int = 0
    acts: int = 0
    respawn_rows: int = 0
    holds: dict[HoldReason, int] = field(default_factory=dict)
    overruns: int = 0


class ControlLoop:
    """Runs arms under a decider. Not re-entrant: ``tick()``/``run()`` from one thread only;
    ``emergency_stop()`` and ``request_stop()`` from any thread."""

    def __init__(
        self,
        arms: Sequence[PiperArm],
        decide: Decider,
        *,
        session_epoch: int,
        config: ControlConfig,
        cameras: Sequence[Camera] = (),
        layout: ObservationLayout | None = None,
        on_tick: Callable[[TickReport], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        objects: ObjectSource | None = None,
    ) -> None:
        """objects: the tracker whose estimate every observation carries as its
        environment_state (what the decider sends of it is the decider's business); a tick
        without a fresh one holds."""
        if not 1 <= len(arms) <= 2:
            raise ValueError(f"one or two arms, got {len(arms)}")
        self.arms = tuple(arms)
        self.action_dim = ARM_ACTION_DIM * len(self.arms)
        self._decide = decide
        self._epoch = session_epoch
        self.config = config
        self._cameras = tuple(cameras)
        self._objects = objects
        # Without a checked layout: every reading of every arm, frames as the cameras give them.
        self._layout = layout
        self._decision: Decision | None = None  # the decision this tick received in time
        self._sent: Observation | None = None  # the observation this tick sent
        self._on_tick = on_tick
        self._clock = clock
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="decide")
        self._inflight: Future[Decision | None] | None = None
        self._next_step = 0
        self._tick = 0
        self._trajectory: FloatArray | None = None  # remaining respawn rows (M, D)
        self._stop = threading.Event()
        self._estop = threading.Event()
        self.stats = LoopStats()

    # ---- control from other threads -------------------------------------------------------------
    def emergency_stop(self, reason: str = "operator") -> None:
        """Latch and send the firmware e-stop on every arm now, from the calling thread.

        Sent directly rather than at the next tick so a hung tick cannot delay it; every arm is
        tried even if one bus fails.
        """
        self._estop.set()
        self._stop.set()
        log.error("emergency stop: %s", reason)
        errors = []
        for arm in self.arms:
            try:
                arm.emergency_stop()
            except ArmError as exc:
                errors.append(str(exc))
        if errors:
            raise ArmError("emergency stop could not be sent to every arm: " + "; ".join(errors))

    def request_stop(self) -> None:
        """Ask ``run()`` to return after the current tick (the arms keep holding, enabled)."""
        self._stop.set()

    @property
    def emergency_stopped(self) -> bool:
        """The e-stop was latched here, or an arm reports it."""
        return self._estop.is_set() or any(a.emergency_stopped for a in self.arms)

    @property
    def next_step_index(self) -> int:
        return self._next_step

    @property
    def executing_respawn(self) -> bool:
        return self._trajectory is not None

    # ---- the loop -----------------------------------------------------------------------------
    def run(self, max_ticks: int | None = None) -> LoopStats:
        """Tick at ``rate_hz`` on monotonic deadlines until stopped (or ``max_ticks``).

        A tick that overruns its period is counted and the schedule re-anchored, so a stall is
        never followed by a burst of catch-up ticks.
        """
        period = self.config.period_s
        next_tick = self._clock()
        done = 0
        while not self._stop.is_set() and (max_ticks is None or done < max_ticks):
            self.tick()
            done += 1
            next_tick += period
            now = self._clock()
            if now > next_tick + period:
                self.stats.overruns += 1
                next_tick = now
            self._stop.wait(max(0.0, next_tick - now))
        if not self._estop.is_set():
            self._hold_all(self._feedback(), HoldReason.NO_DECISION, "loop stopped")
        return self.stats

    def close(self) -> None:
        # Do not wait for a hung decide(): it holds no resources the arms need.
        self._executor.shutdown(wait=False, cancel_futures=True)

    def tick(self) -> TickReport:
        self._tick += 1
        self.stats.ticks += 1
        self._decision = None
        self._sent = None
        if self._estop.is_set() or any(a.emergency_stopped for a in self.arms):
            return self._report(TickReport(self._tick, None, Outcome.EMERGENCY_STOP, detail="latched"))

        feedback = self._feedback()
        now = self._clock()
        stale = [
            f"{arm.name} ({fb.age_s(now) * 1000:.0f} ms)"
            for arm, fb in zip(self.arms, feedback, strict=True)
            if fb.age_s(now) > self.config.feedback_timeout_s
        ]
        if stale:
            return self._hold(
                feedback, None, HoldReason.FEEDBACK_LOST, "no fresh feedback from " + ", ".join(stale)
            )

        faults = [self._fault(arm.name, fb) for arm, fb in zip(self.arms, feedback, strict=True)]
        if any(faults):
            # Never re-enabled automatically: the cause may be the hardware e-stop button.
            return self._hold(feedback, None, HoldReason.ARM_FAULT, "; ".join(f for f in faults if f))

        objects = None
        if self._objects is not None:
            objects = self._objects.latest(now)
            if objects is None:
                age = self._objects.age_s(now)
                last = "none received yet" if age is None else f"the last is {age * 1000:.0f} ms old"
                return self._hold(
                    feedback,
                    None,
                    HoldReason.OBJECTS_LOST,
                    f"no object estimate younger than {self._objects.max_age_s * 1000:.0f} ms ({last})",
                )

        step = self._next_step
        self._next_step += 1
        observation = self._observation(feedback, step, objects)
        self._sent = observation
        decision, reason, detail = self._await_decision(observation)
        self._decision = decision
        if decision is None:
            assert reason is not None
            return self._hold(feedback, step, reason, detail)
        return self._execute(decision, feedback, step)

    # ---- pieces of a tick ---------------------------------------------------------------------
    @staticmethod
    def _fault(name: str, fb: ArmFeedback) -> str:
        if not fb.all_enabled:
            off = [i + 1 for i, on in enumerate(fb.motors_enabled) if not on]
            return f"{name}: motor(s) {off} report disabled"
        if fb.in_emergency_stop:
            return f"{name}: the arm reports an emergency stop"
        if fb.status is not None and fb.status.error_code:
            return f"{name}: arm error code {fb.status.error_code:#06x}"
        return ""

    def _feedback(self) -> tuple[ArmFeedback, ...]:
        return tuple(arm.feedback() for arm in self.arms)

    def _observation(
        self, feedback: Sequence[ArmFeedback], step: int, objects: FloatArray | None = None
    ) -> Observation:
        layout = self._layout
        if layout is None:
            state = np.concatenate([fb.state_vector() for fb in feedback]).astype(np.float32)
        else:
            state = layout.state(feedback)
        images: dict[str, ImageArray] = {}
        for cam in self._cameras:
            img = cam.latest()
            if img is not None and layout is not None:
                img = layout.image(cam.name, img)
            if img is not None:
                images[cam.name] = img
        return Observation(
            state=state,
            environment_state=objects,
            images=images,
            timestamp_ns=time.monotonic_ns(),
            step_index=step,
        )

    def _await_decision(self, observation: Observation) -> tuple[Decision | None, HoldReason | None, str]:
        if self._inflight is not None and not self._inflight.done():
            return None, HoldReason.DECIDER_BUSY, "the previous decision is still running"
        deadline_s = self.config.decision_deadline_s
        future = self._executor.submit(self._decide, observation, deadline_s)
        self._inflight = future
        try:
            decision = future.result(timeout=deadline_s)
        except FutureTimeout:
            # The worker keeps running; its result is never read (this tick's observation is gone).
            return None, HoldReason.DEADLINE_MISSED, f"no decision within {deadline_s * 1000:.0f} ms"
        except Exception as exc:
            return None, HoldReason.DECIDER_ERROR, f"{type(exc).__name__}: {exc}"
        if decision is None:
            return None, HoldReason.NO_DECISION, "decider returned no decision"
        if decision.step_index != observation.step_index or decision.session_epoch != self._epoch:
            return (
                None,
                HoldReason.STALE_DECISION,
                f"decision for step {decision.step_index} epoch {decision.session_epoch}, "
                f"expected step {observation.step_index} epoch {self._epoch}",
            )
        return decision, None, ""

    def _execute(self, decision: Decision, feedback: tuple[ArmFeedback, ...], step: int) -> TickReport:
        if decision.kind is DecisionKind.HOLD:
            return self._hold(
                feedback, step, HoldReason.SAFEGUARD_HOLD, decision.reason or "safeguard said hold"
            )
        if decision.kind is DecisionKind.RESPAWN:
            assert decision.trajectory is not None
            traj = decision.trajectory
            if traj.shape[0] < 1 or traj.shape[1] != self.action_dim or not np.all(np.isfinite(traj)):
                return self._hold(
                    feedback,
                    step,
                    HoldReason.INVALID_DECISION,
                    f"respawn trajectory of shape {traj.shape} unusable",
                )
            log.warning("respawn: %d rows (%s)", traj.shape[0], decision.reason)
            self._trajectory = np.array(traj, dtype=np.float32)
        if self._trajectory is not None:
            row, self._trajectory = self._trajectory[0], self._trajectory[1:]
            if len(self._trajectory) == 0:
                self._trajectory = None
            error = self._tracking_error(row, feedback)
            if error > self.config.respawn_tolerance_rad:
                return self._hold(
                    feedback,
                    step,
                    HoldReason.RESPAWN_REJECTED,
                    f"respawn row is {error:.3f} rad from the measured joints "
                    f"(tolerance {self.config.respawn_tolerance_rad})",
                )
            return self._actuate(row, feedback, step, Outcome.RESPAWN)
        assert decision.action is not None
        action = decision.action
        if action.shape != (self.action_dim,) or not np.all(np.isfinite(action)):
            return self._hold(
                feedback,
                step,
                HoldReason.INVALID_DECISION,
                f"action of shape {action.shape} (need ({self.action_dim},), finite)",
            )
        return self._actuate(action, feedback, step, Outcome.ACT)

    def _tracking_error(self, row: FloatArray, feedback: Sequence[ArmFeedback]) -> float:
        errs = [
            float(np.max(np.abs(row[i * ARM_ACTION_DIM : i * ARM_ACTION_DIM + 6] - fb.positions_rad)))
            for i, fb in enumerate(feedback)
        ]
        return max(errs)

    def _actuate(
        self, target: FloatArray, feedback: tuple[ArmFeedback, ...], step: int, outcome: Outcome
    ) -> TickReport:
        commands = []
        try:
            for i, arm in enumerate(self.arms):
                seg = target[i * ARM_ACTION_DIM : (i + 1) * ARM_ACTION_DIM]
                commands.append(arm.command(seg[:6], float(seg[6])))
        except EmergencyStopped:
            return self._report(TickReport(self._tick, step, Outcome.EMERGENCY_STOP, detail="latched"))
        except ArmError as exc:
            return self._hold(feedback, step, HoldReason.COMMAND_FAILED, str(exc))
        if outcome is Outcome.ACT:
            self.stats.acts += 1
        else:
            self.stats.respawn_rows += 1
        return self._report(
            TickReport(self._tick, step, outcome, commands=tuple(commands), feedback=feedback)
        )

    def _hold(
        self, feedback: tuple[ArmFeedback, ...], step: int | None, reason: HoldReason, detail: str
    ) -> TickReport:
        if self._trajectory is not None:
            detail += "; respawn trajectory aborted"
            self._trajectory = None
        self.stats.holds[reason] = self.stats.holds.get(reason, 0) + 1
        commands = self._hold_all(feedback, reason, detail)
        return self._report(
            TickReport(self._tick, step, Outcome.HOLD, reason, detail, commands=commands, feedback=feedback)
        )

    def _hold_all(
        self, feedback: Sequence[ArmFeedback], reason: HoldReason, detail: str
    ) -> tuple[ArmCommand, ...]:
        log.warning("hold (%s): %s", reason.value, detail)
        commands = []
        for arm, fb in zip(self.arms, feedback, strict=True):
            # Each arm independently: one arm's dead bus must not stop the other from holding.
            try:
                commands.append(arm.hold(fb))
            except ArmError as exc:
                log.error("arm %s: hold could not be commanded: %s", arm.name, exc)
        return tuple(commands)

    def _report(self, report: TickReport) -> TickReport:
        if self._sent is not None and report.step_index is not None:
            report = dataclasses.replace(report, decision=self._decision, observation=self._sent)
        if self._on_tick is not None:
            self._on_tick(report)
        return report
