"""The AgileX Piper driver: one ``PiperBus`` per CAN channel, one ``PiperArm`` on top of it.

``PiperBus`` owns the python-can bus: a reader thread decodes every feedback frame into a cache
(stamped with the local monotonic clock on arrival, because socketcan stamps frames with wall
time) and a lock serialises sends from the control loop and the emergency-stop path.
``PiperArm`` is the arm as the control loop sees it: enable, command (clamped to the joint
limits), hold, emergency stop. Nothing here knows about gRPC or policies.

Safety: there is no method that disables the motors. Disabling cuts motor power and the arm
falls; every safe stop in this client is either *hold* (command the measured position) or the
firmware's emergency stop (0x150 0x01). Leaving the emergency stop also cuts power for a moment
and lives apart, behind its checks, in ``clients.robot.resume``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np
import numpy.typing as npt

from clients.robot import protocol as p
from clients.robot.config import ArmConfig

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float32]
Clock = Callable[[], float]

# Joint limits [rad] (the vendor SDK's table in piper_sdk ``piper_param/piper_param_manager.py``, the
# same as the sim arm's MJCF ranges) and gripper opening [m].
JOINT_LOWER_RAD = np.array([-2.618, 0.0, -2.967, -1.745, -1.22, -2.094], dtype=np.float64)
JOINT_UPPER_RAD = np.array([2.618, 3.14, 0.0, 1.745, 1.22, 2.094], dtype=np.float64)
GRIPPER_MIN_M = 0.0
GRIPPER_MAX_M = 0.07

# Per arm: 6 joints + gripper in the action, 3 x 7 in observation.state.
ARM_ACTION_DIM = 7
ARM_STATE_DIM = 21

_RECV_POLL_S = 0.05  # how often the reader thread checks for shutdown when the bus is silent
_ERROR_BACKOFF_S = 0.1  # after a bus error, so an unplugged adapter does not spin a core


class ArmError(RuntimeError):
    """The arm refused, failed or is in a state where the request cannot be carried out."""


class EmergencyStopped(ArmError):
    """The arm was emergency-stopped; only an operator's explicit resume clears it."""


def clamp_to_limits(joints_rad: npt.ArrayLike, gripper_m: float) -> tuple[FloatArray, float, bool]:
    """Clamp 6 joint targets [rad] and a gripper opening [m] to the Piper's limits.

    Returns (joints, gripper, clamped) where ``clamped`` says whether anything moved. Raises
    ValueError on a wrong shape or non-finite values (a NaN must never become a motor target).
    """
    q = np.asarray(joints_rad, dtype=np.float64)
    if q.shape != (p.NUM_JOINTS,):
        raise ValueError(f"joint targets must be ({p.NUM_JOINTS},), got {q.shape}")
    if not (np.all(np.isfinite(q)) and math.isfinite(gripper_m)):
        raise ValueError(f"joint/gripper targets must be finite, got {q.tolist()} / {gripper_m}")
    qc = np.clip(q, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
    gc = min(max(float(gripper_m), GRIPPER_MIN_M), GRIPPER_MAX_M)
    clamped = bool(np.any(qc != q)) or gc != gripper_m
    return qc.astype(np.float32), gc, clamped


@dataclass(frozen=True, slots=True)
class ArmFeedback:
    """A consistent snapshot of one arm's feedback.

    positions_rad / velocities_rad_s / efforts_nm: (6,) float32 joint values.
    gripper_m, gripper_velocity_m_s, gripper_effort_nm: gripper opening, its rate, squeeze torque.
    motors_enabled: per motor, from the low-speed frames (False until one arrived).
    position_stamp_s: arrival time (monotonic) of the *oldest* of the four position frames
        (J1J2, J3J4, J5J6, gripper); None until all four have arrived once.
    motor_stamp_s: the same for the six high-speed motor frames (velocities, efforts).
    """

    positions_rad: FloatArray
    gripper_m: float
    velocities_rad_s: FloatArray
    gripper_velocity_m_s: float
    efforts_nm: FloatArray
    gripper_effort_nm: float
    motors_enabled: tuple[bool, ...]
    status: p.ArmStatus | None
    position_stamp_s: float | None
    motor_stamp_s: float | None
    status_stamp_s: float | None = None

    def position_age_s(self, now_s: float) -> float:
        return math.inf if self.position_stamp_s is None else now_s - self.position_stamp_s

    def age_s(self, now_s: float) -> float:
        """Age of the stalest frame the observation needs (positions and motor info)."""
        if self.position_stamp_s is None or self.motor_stamp_s is None:
            return math.inf
        return now_s - min(self.position_stamp_s, self.motor_stamp_s)

    @property
    def all_enabled(self) -> bool:
        return all(self.motors_enabled)

    @property
    def in_emergency_stop(self) -> bool:
        """The firmware reports its emergency-stop state (set by 0x150, e.g. from another program)."""
        return self.status is not None and self.status.arm_status == p.ARM_STATUS_EMERGENCY_STOP

    def state_vector(self) -> FloatArray:
        """(21,) float32: 6 positions + gripper, 6 velocities + gripper rate, 6 efforts + gripper."""
        return np.concatenate(
            [
                self.positions_rad,
                [self.gripper_m],
                self.velocities_rad_s,
                [self.gripper_velocity_m_s],
                self.efforts_nm,
                [self.gripper_effort_nm],
            ]
        ).astype(np.float32)


class _FeedbackCache:
    """Latest feedback values, written by the reader thread, read as snapshots under one lock."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.positions = np.zeros(p.NUM_JOINTS, dtype=np.float32)
        self.velocities = np.zeros(p.NUM_JOINTS, dtype=np.float32)
        self.efforts = np.zeros(p.NUM_JOINTS, dtype=np.float32)
        self.gripper_m = 0.0
        self.gripper_velocity = 0.0
        self.gripper_effort = 0.0
        self.enabled = [False] * p.NUM_JOINTS
        self.status: p.ArmStatus | None = None
        self.status_stamp: float | None = None
        # arrival times: 3 joint pairs + gripper; 6 high-speed motor frames
        self.position_stamps: list[float | None] = [None] * 4
        self.motor_stamps: list[float | None] = [None] * p.NUM_JOINTS
        self.frames_received = 0

    def apply(self, fb: p.Feedback, now_s: float) -> None:
        if isinstance(fb, p.JointPairFeedback):
            self.positions[fb.first_joint : fb.first_joint + 2] = fb.angles_rad
            self.position_stamps[fb.first_joint // 2] = now_s
        elif isinstance(fb, p.GripperFeedback):
            last = self.position_stamps[3]
            # The gripper has no speed field: differentiate successive strokes.
            if last is not None and now_s > last:
                self.gripper_velocity = (fb.opening_m - self.gripper_m) / (now_s - last)
            self.gripper_m = fb.opening_m
            self.gripper_effort = fb.effort_nm
            self.position_stamps[3] = now_s
        elif isinstance(fb, p.MotorHighSpeedFeedback):
            self.velocities[fb.joint] = fb.speed_rad_s
            self.efforts[fb.joint] = fb.effort_nm
            self.motor_stamps[fb.joint] = now_s
        elif isinstance(fb, p.MotorLowSpeedFeedback):
            self.enabled[fb.joint] = fb.enabled
        else:
            self.status = fb
            self.status_stamp = now_s

    def snapshot(self) -> ArmFeedback:
        pos = None if None in self.position_stamps else min(s for s in self.position_stamps if s is not None)
        mot = None if None in self.motor_stamps else min(s for s in self.motor_stamps if s is not None)
        return ArmFeedback(
            positions_rad=self.positions.copy(),
            gripper_m=self.gripper_m,
            velocities_rad_s=self.velocities.copy(),
            gripper_velocity_m_s=self.gripper_velocity,
            efforts_nm=self.efforts.copy(),
            gripper_effort_nm=self.gripper_effort,
            motors_enabled=tuple(self.enabled),
            status=self.status,
            position_stamp_s=pos,
            motor_stamp_s=mot,
            status_stamp_s=self.status_stamp,
        )


class PiperBus:
    """One CAN channel with one Piper: decoded feedback in, encoded frames out.

    Use as a context manager, or call ``start()`` and ``close()``. The bus is owned (closed on
    ``close()``) when built by ``open()``; a bus passed in is closed too, since this class is its
    only reader.
    """

    def __init__(self, bus: can.BusABC, *, name: str = "arm", clock: Clock = time.monotonic) -> None:
        self._bus = bus
        self.name = name
        self._clock = clock
        self._cache = _FeedbackCache()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read_loop, name=f"piper-rx-{name}", daemon=True)
        self._last_error: str | None = None

    @classmethod
    def open(cls, config: ArmConfig, *, clock: Clock = time.monotonic) -> PiperBus:
        kwargs = dict(config.bus_options)
        if config.bitrate is not None and config.interface != "virtual":
            kwargs.setdefault("bitrate", config.bitrate)
        try:
            bus = can.Bus(interface=config.interface, channel=config.channel, **kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            hint = (
                f" (is it up? sudo ip link set {config.channel} up type can bitrate {config.bitrate or 1000000})"
                if config.interface == "socketcan"
                else ""
            )
            raise ArmError(
                f"arm {config.name}: cannot open {config.interface} {config.channel}: {exc}{hint}"
            ) from exc
        return cls(bus, name=config.name, clock=clock)

    def start(self) -> PiperBus:
        self._thread.start()
        return self

    def __enter__(self) -> PiperBus:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._bus.shutdown()

    def clock(self) -> float:
        """The clock feedback is stamped with."""
        return self._clock()

    @property
    def last_error(self) -> str | None:
        return self._last_error

    def send(self, frame: p.Frame) -> None:
        """Send one frame; raises ArmError when the bus refuses it (buffer full, adapter gone)."""
        msg = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False)
        with self._send_lock:
            try:
                self._bus.send(msg, timeout=0.01)
            except can.CanError as exc:
                self._last_error = str(exc)
                raise ArmError(
                    f"arm {self.name}: CAN send of {frame.arbitration_id:#x} failed: {exc}"
                ) from exc

    def snapshot(self) -> ArmFeedback:
        with self._cache.cond:
            return self._cache.snapshot()

    def wait_for(self, predicate: Callable[[ArmFeedback], bool], timeout_s: float) -> ArmFeedback | None:
        """Block until a snapshot satisfies ``predicate`` (re-checked on every frame); None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cache.cond:
            while True:
                snap = self._cache.snapshot()
                if predicate(snap):
                    return snap
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cache.cond.wait(remaining)

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=_RECV_POLL_S)
            except (can.CanError, OSError) as exc:
                self._last_error = str(exc)
                log.warning("arm %s: CAN receive failed: %s", self.name, exc)
                self._stop.wait(_ERROR_BACKOFF_S)
                continue
            if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.dlc != 8:
                continue
            try:
                fb = p.decode_feedback(p.Frame(msg.arbitration_id, bytes(msg.data)))
            except p.ProtocolError as exc:
                log.debug("arm %s: undecodable frame: %s", self.name, exc)
                continue
            if fb is None:
                continue
            now = self._clock()
            with self._cache.cond:
                self._cache.apply(fb, now)
                self._cache.frames_received += 1
                self._cache.cond.notify_all()


@dataclass(frozen=True, slots=True)
class ArmCommand:
    """What was actually sent: joints (6,) [rad] and gripper opening [m], after clamping."""

    joints_rad: FloatArray
    gripper_m: float
    clamped: bool


class PiperArm:
    """One Piper as the control loop uses it."""

    def __init__(self, bus: PiperBus, config: ArmConfig) -> None:
        self.bus = bus
        self.config = config
        self.name = config.name
        self._last_command: ArmCommand | None = None
        self._estopped = threading.Event()

    @property
    def emergency_stopped(self) -> bool:
        return self._estopped.is_set()

    @property
    def last_command(self) -> ArmCommand | None:
        return self._last_command

    def feedback(self) -> ArmFeedback:
        return self.bus.snapshot()

    def enable(self, timeout_s: float, *, min_enable_frames: int = 1) -> ArmFeedback:
        """Bring the arm under CAN control without moving it.

        1. wait for complete position feedback (we must know where the arm is);
        2. 0x151: CAN control, MOVE J, configured speed;
        3. command the measured position, so the first target after enabling is "stay here";
        4. 0x471 enable all motors, repeated until every motor reports enabled (0x261..0x266 bit 6);
        5. 0x159 gripper enable, at its measured opening.
        ``min_enable_frames``: send at least this many 0x471 enables even if the drivers
        acknowledge the first. Raises ArmError on timeout; the motors are never disabled on failure.
        """
        if self.emergency_stopped:
            raise EmergencyStopped(f"arm {self.name}: emergency-stopped; resume explicitly first")
        deadline = time.monotonic() + timeout_s
        # The status frame too: an arm already in emergency stop must not be "enabled" around it.
        fb = self.bus.wait_for(lambda s: s.position_stamp_s is not None and s.status is not None, timeout_s)
        if fb is None:
            raise ArmError(
                f"arm {self.name}: no joint/gripper feedback within {timeout_s:.1f} s "
                f"(is the arm powered, on this channel, at 1 Mbit/s?)"
            )
        if fb.in_emergency_stop:
            raise EmergencyStopped(
                f"arm {self.name}: the arm reports an emergency stop; once the cause is cleared and "
                "the arm rests on its support, leave it with python -m clients.robot --resume-estop "
                "(docs/robot.md: it cuts motor power)"
            )
        self._send_targets(fb.positions_rad, fb.gripper_m, include_gripper=False)
        sent = 0
        while True:
            self.bus.send(p.encode_motor_enable(p.ALL_MOTORS))
            sent += 1
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ArmError(f"arm {self.name}: motors did not report enabled within {timeout_s:.1f} s")
            # Re-send the enable every 100 ms until the drivers acknowledge it.
            got = self.bus.wait_for(lambda s: s.all_enabled, min(0.1, remaining))
            if got is not None and sent >= min_enable_frames:
                break
        fb = self.bus.snapshot()
        self.command(fb.positions_rad, fb.gripper_m)
        log.info("arm %s: enabled at %s rad", self.name, np.round(fb.positions_rad, 3).tolist())
        return fb

    def command(self, joints_rad: npt.ArrayLike, gripper_m: float) -> ArmCommand:
        """Clamp to the limits and send joint + gripper targets. Raises EmergencyStopped after an e-stop."""
        if self.emergency_stopped:
            raise EmergencyStopped(f"arm {self.name}: emergency-stopped; no motion commands are sent")
        q, g, clamped = clamp_to_limits(joints_rad, gripper_m)
        if clamped:
            log.debug("arm %s: target clamped to joint limits", self.name)
        self._send_targets(q, g, include_gripper=True)
        cmd = ArmCommand(joints_rad=q, gripper_m=g, clamped=clamped)
        self._last_command = cmd
        return cmd

    def hold(self, feedback: ArmFeedback | None = None) -> ArmCommand:
        """Command the measured joint position, i.e. stop where the arm is now.

        The gripper target is min(last gripper target, measured opening): a gripper squeezing an
        object measures the object's width, and commanding that width would release the squeeze
        and drop the object; the minimum keeps the grip but never opens the gripper further.
        """
        fb = feedback if feedback is not None else self.bus.snapshot()
        if fb.position_stamp_s is None:
            raise ArmError(f"arm {self.name}: cannot hold, the arm's position was never received")
        grip = fb.gripper_m
        if self._last_command is not None:
            grip = min(grip, self._last_command.gripper_m)
        return self.command(fb.positions_rad, grip)

    def emergency_stop(self) -> None:
        """Send the firmware emergency stop (0x150 0x01) and refuse motion commands from now on.

        Latched before sending, so a concurrent control tick can no longer command motion even if
        the frame cannot be sent (the error is raised after latching).
        """
        self._estopped.set()
        log.error("arm %s: EMERGENCY STOP", self.name)
        self.bus.send(p.encode_emergency_stop())

    def enable_after_reset(self, timeout_s: float) -> ArmFeedback:
        """The enable sequence after the firmware left its emergency stop (``clients.robot.resume``).

        The reset that leaves the stop cuts motor power, and the vendor's procedure re-enables
        the arm twice afterwards: at least two 0x471 frames are sent, at the measured pose.
        Only ``resume.resume_from_emergency_stop`` calls this, after its checks and the reset.
        """
        self._estopped.clear()
        self._last_command = None
        return self.enable(timeout_s, min_enable_frames=2)

    def _send_targets(self, joints_rad: npt.ArrayLike, gripper_m: float, *, include_gripper: bool) -> None:
        # 0x151 precedes every target set, as in the vendor's examples: it re-asserts CAN control
        # and MOVE J if the arm was switched to teach mode (or power-cycled) in between.
        self.bus.send(p.encode_motion_control(self.config.speed_percent))
        for frame in p.encode_joint_targets([float(x) for x in np.asarray(joints_rad).tolist()]):
            self.bus.send(frame)
        if include_gripper:
            self.bus.send(p.encode_gripper(gripper_m, self.config.gripper_effort_nm))
