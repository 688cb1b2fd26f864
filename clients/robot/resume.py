"""Leaving a Piper's emergency stop: the one place in this client that can build the reset frame.

The firmware leaves its emergency stop only on 0x150 with byte 0 = 0x02. The vendor SDK lists
that value as "resume" (``EmergencyStop`` / ``MotionCtrl_1``), yet its ``ResetPiper()`` sends the
very same frame and is documented as "the robot will immediately lose power and fall down,
clearing all errors and internal flags" (piper_sdk ``interface/piper_interface_v2.py``). The
SDK's demo list says of ``piper_ctrl_stop.py`` that after the stop the arm must be reset "and
re-enabled twice" before normal control (piper_sdk ``demo/V2/README.MD``).

So a resume is a controlled power cut, and it is done here only when it cannot drop the arm:

1. the arm reports an emergency stop (0x2A1 ``arm_status`` 0x01): an arm that is not stopped is
   never reset;
2. it is at rest, judged from its own feedback over ``RestCriteria.window_s``: every frame
   fresh, every motor speed (0x251..0x256) and the gripper's rate below a bound, no joint moved
   more than ``max_travel_rad`` (0x2A5..0x2A7). The firmware's stop damps the joints and the arm
   sinks slowly: a sinking arm is not yet resting on anything;
3. an operator confirms the arm is supported (on its rest pose or a fixture, or held), which no
   sensor on the arm can tell;
4. the rest check again, right before sending: the confirmation may have taken minutes;
5. the reset itself (``0x150 02 00 00 00 00 00 00``, i.e. ``MotionCtrl_1(0x02, 0x00, 0x00)``);
6. once the arm reports that it left the stop: the enable sequence at the measured pose, with
   at least two motor-enable frames (``PiperArm.enable_after_reset``).

Anything unmet raises ``ResumeRefused`` before a frame is sent.
"""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import TextIO

import numpy as np
import numpy.typing as npt

from clients.robot import protocol as p
from clients.robot.piper import ArmError, ArmFeedback, PiperArm

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float32]


class ResumeRefused(ArmError):
    """A resume was refused before anything was sent to the arm."""


@dataclass(frozen=True, slots=True)
class RestCriteria:
    """What "at rest" means: bounds on the arm's own feedback over a window.

    window_s: how long the arm must be seen still. max_speed_rad_s: bound on every motor speed
    frame. max_travel_rad: bound on each joint's spread (max - min) of positions over the window.
    max_gripper_speed_m_s: bound on the gripper's rate. feedback_timeout_s: longest gap between
    two complete feedback sets (and the oldest a status frame may be).
    """

    window_s: float = 1.0
    max_speed_rad_s: float = 0.02
    max_travel_rad: float = 0.005
    max_gripper_speed_m_s: float = 0.002
    feedback_timeout_s: float = 0.1

    def __post_init__(self) -> None:
        values = (
            self.window_s,
            self.max_speed_rad_s,
            self.max_travel_rad,
            self.max_gripper_speed_m_s,
            self.feedback_timeout_s,
        )
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"rest criteria must be positive and finite, got {self}")


@dataclass(frozen=True, slots=True)
class RestObservation:
    """What the arm reported over one rest window.

    positions_rad: (6,) the last measured joint positions. max_speed_rad_s / max_travel_rad: the
    largest motor speed and joint spread seen. samples: complete feedback sets seen.
    reason: why the arm is not at rest ("" when it is).
    """

    arm: str
    at_rest: bool
    reason: str
    samples: int
    window_s: float
    max_speed_rad_s: float
    max_travel_rad: float
    positions_rad: FloatArray


Confirm = Callable[[RestObservation], bool]


def _complete(s: ArmFeedback) -> bool:
    return s.position_stamp_s is not None and s.motor_stamp_s is not None and s.status is not None


def _after(s: ArmFeedback, t: float) -> bool:
    return (
        s.position_stamp_s is not None
        and s.motor_stamp_s is not None
        and s.position_stamp_s > t
        and s.motor_stamp_s > t
    )


def _newer(s: ArmFeedback, last: ArmFeedback) -> bool:
    assert last.position_stamp_s is not None
    assert last.motor_stamp_s is not None
    return (
        s.position_stamp_s is not None
        and s.motor_stamp_s is not None
        and s.position_stamp_s > last.position_stamp_s
        and s.motor_stamp_s > last.motor_stamp_s
    )


def observe_rest(arm: PiperArm, criteria: RestCriteria) -> RestObservation:
    """Watch the arm's feedback for ``criteria.window_s`` and judge whether it is at rest.

    Blocks for about the window (returns early once a criterion fails). Each sample is a
    complete feedback set newer than the previous one, so the speeds and positions judged are
    ones the arm sent during the window, never a cached value from before it.
    """
    bus = arm.bus
    start = bus.clock()
    # The first sample too must have arrived inside the window, not be a cached one from before.
    first = bus.wait_for(lambda s: _complete(s) and _after(s, start), criteria.feedback_timeout_s)
    if first is None:
        return _observation(arm, [], criteria, "no fresh joint, motor and status feedback")
    samples = [first]
    while True:
        last = samples[-1]
        reason = _why_not_at_rest(samples, criteria, bus.clock())
        if reason:
            return _observation(arm, samples, criteria, reason)
        if bus.clock() - start >= criteria.window_s and len(samples) >= 2:
            return _observation(arm, samples, criteria, "")
        nxt = bus.wait_for(functools.partial(_newer, last=last), criteria.feedback_timeout_s)
        if nxt is None:
            return _observation(
                arm, samples, criteria, f"feedback stopped for more than {criteria.feedback_timeout_s:.2f} s"
            )
        samples.append(nxt)


def _why_not_at_rest(samples: list[ArmFeedback], criteria: RestCriteria, now_s: float) -> str:
    last = samples[-1]
    if last.status is None or not last.in_emergency_stop:
        return "the arm no longer reports an emergency stop"
    if last.status_stamp_s is None or now_s - last.status_stamp_s > criteria.feedback_timeout_s:
        return "its status frame (0x2A1) is stale"
    speed = max(float(np.max(np.abs(s.velocities_rad_s))) for s in samples)
    if speed > criteria.max_speed_rad_s:
        return f"a joint moves at {speed:.3f} rad/s (bound {criteria.max_speed_rad_s} rad/s)"
    grip = max(abs(s.gripper_velocity_m_s) for s in samples)
    if grip > criteria.max_gripper_speed_m_s:
        return f"the gripper moves at {grip:.4f} m/s (bound {criteria.max_gripper_speed_m_s} m/s)"
    travel = _travel(samples)
    if travel > criteria.max_travel_rad:
        return f"a joint moved {travel:.4f} rad during the check (bound {criteria.max_travel_rad} rad)"
    return ""


def _travel(samples: list[ArmFeedback]) -> float:
    q = np.stack([s.positions_rad for s in samples]).astype(np.float64)
    return float(np.max(q.max(axis=0) - q.min(axis=0)))


def _observation(
    arm: PiperArm, samples: list[ArmFeedback], criteria: RestCriteria, reason: str
) -> RestObservation:
    return RestObservation(
        arm=arm.name,
        at_rest=not reason,
        reason=reason,
        samples=len(samples),
        window_s=criteria.window_s,
        max_speed_rad_s=max(
            (float(np.max(np.abs(s.velocities_rad_s))) for s in samples), default=float("nan")
        ),
        max_travel_rad=_travel(samples) if samples else float("nan"),
        positions_rad=samples[-1].positions_rad.copy()
        if samples
        else np.full(p.NUM_JOINTS, np.nan, np.float32),
    )


def _reset_frame(observation: RestObservation) -> p.Frame:
    """0x150 byte0 0x02, the vendor's reset: built only from an observation that found the arm at rest."""
    if not observation.at_rest:
        raise ResumeRefused(f"arm {observation.arm}: not at rest ({observation.reason}); no reset sent")
    return p.Frame(p.ID_EMERGENCY_STOP, bytes([p.ESTOP_RESET, 0, 0, 0, 0, 0, 0, 0]))


def confirm_on_terminal(stdin: TextIO | None = None, stdout: TextIO | None = None) -> Confirm:
    """An interactive confirmation: the operator types ``supported <arm name>``.

    Raises ResumeRefused at once when ``stdin`` is not a terminal (a resume must not be confirmed
    by whatever happens to be piped in; use the explicit flag instead).
    """
    inp = stdin if stdin is not None else sys.stdin
    out = stdout if stdout is not None else sys.stderr
    if not inp.isatty():
        raise ResumeRefused(
            "--resume-estop: standard input is not a terminal, so nobody can confirm the arm is supported; "
            "run it interactively or pass --confirm-arm-supported"
        )

    def confirm(obs: RestObservation) -> bool:
        expected = f"supported {obs.arm}"
        out.write(
            f"\narm {obs.arm}: in emergency stop, at rest for {obs.window_s:.1f} s at joints "
            f"{np.round(obs.positions_rad, 3).tolist()} rad.\n"
            "Leaving the stop CUTS MOTOR POWER (the vendor's ResetPiper: the arm falls if nothing holds it),\n"
            "then re-enables the motors at the measured pose.\n"
            f"Make sure the arm rests on its support or is held, then type '{expected}' (anything else aborts): "
        )
        out.flush()
        answer = inp.readline()
        return answer.strip() == expected

    return confirm


def confirmed_by_flag(obs: RestObservation) -> bool:
    """``--confirm-arm-supported``: the operator confirmed on the command line."""
    log.warning("arm %s: support confirmed by --confirm-arm-supported", obs.arm)
    return True


def resume_from_emergency_stop(
    arm: PiperArm, confirm: Confirm, *, timeout_s: float, criteria: RestCriteria | None = None
) -> ArmFeedback:
    """The whole resume (module docstring, steps 1-6); returns the feedback after enabling.

    Raises ResumeRefused when the arm is not stopped, not at rest, or the operator declines
    (nothing was sent), ArmError when the arm does not leave the stop or enable after the reset.
    """
    crit = criteria if criteria is not None else RestCriteria()
    fb = arm.bus.wait_for(lambda s: s.status is not None, timeout_s)
    if fb is None:
        raise ResumeRefused(
            f"arm {arm.name}: no status frame (0x2A1) within {timeout_s:.1f} s; no reset sent"
        )
    if arm.emergency_stopped and not fb.in_emergency_stop:
        # Stopped by this process a moment ago: give the firmware's status frame time to say so.
        fb = arm.bus.wait_for(lambda s: s.in_emergency_stop, timeout_s) or fb
    if not fb.in_emergency_stop:
        raise ResumeRefused(f"arm {arm.name}: not in an emergency stop, nothing to resume; no reset sent")
    first = observe_rest(arm, crit)
    if not first.at_rest:
        raise ResumeRefused(
            f"arm {arm.name}: not at rest ({first.reason}); no reset sent. "
            "Let it settle on its support, then try again"
        )
    if not confirm(first):
        raise ResumeRefused(
            f"arm {arm.name}: the operator did not confirm the arm is supported; no reset sent"
        )
    # Re-checked right before sending: the arm may have been moved while the operator decided.
    again = observe_rest(
        arm,
        RestCriteria(
            window_s=min(crit.window_s, 0.5),
            max_speed_rad_s=crit.max_speed_rad_s,
            max_travel_rad=crit.max_travel_rad,
            max_gripper_speed_m_s=crit.max_gripper_speed_m_s,
            feedback_timeout_s=crit.feedback_timeout_s,
        ),
    )
    moved = float(np.max(np.abs(again.positions_rad - first.positions_rad))) if again.at_rest else 0.0
    if not again.at_rest or moved > crit.max_travel_rad:
        why = again.reason or f"it moved {moved:.4f} rad since the operator confirmed"
        raise ResumeRefused(f"arm {arm.name}: not at rest any more ({why}); no reset sent")
    frame = _reset_frame(again)
    log.warning(
        "arm %s: leaving the emergency stop: reset (0x150 0x02, motor power off), then enable", arm.name
    )
    sent_at = arm.bus.clock()
    arm.bus.send(frame)
    left = arm.bus.wait_for(
        lambda s: s.status_stamp_s is not None and s.status_stamp_s > sent_at and not s.in_emergency_stop,
        timeout_s,
    )
    if left is None:
        raise ArmError(f"arm {arm.name}: still in emergency stop {timeout_s:.1f} s after the reset")
    return arm.enable_after_reset(timeout_s)
