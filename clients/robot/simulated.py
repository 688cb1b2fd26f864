"""A simulated Piper on a python-can bus: for tests and for dry runs without hardware.

It speaks the same frames as the real arm (as piper_sdk ``piper_msgs/msg_v2`` defines them): publishes status, joint, gripper and
motor feedback at ``feedback_hz``; tracks commanded joint and gripper targets with a rate limit
(rated speed x the commanded speed percent) once its motors are enabled and CAN control was
selected; honours motor enable (0x471), the emergency stop (0x150 0x01: with
``estop_descent_rad_s`` > 0 the joints sink toward ``rest_joints_rad`` at that speed, as the
firmware's damped stop lets a real arm sink) and the reset that leaves it (0x150 0x02: the stop
is cleared and every motor loses power, as the vendor documents for ``ResetPiper``); and records
every frame it receives so tests can check exactly what the client sent.

It is kinematic only: a disabled real arm falls under gravity, this one just stops, so a test
must check that no disable frame was *sent* rather than watch the arm fall; a reset that arrives
while the joints move is counted in ``resets_while_moving`` (a real arm would have dropped).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import can
import numpy as np

from clients.robot import protocol as p

RATED_JOINT_SPEED_RAD_S = 3.0  # at speed_percent 100
RATED_GRIPPER_SPEED_M_S = 0.1


class SimulatedPiper:
    """A kinematic Piper answering on ``bus`` (python-can's ``virtual`` bus in tests)."""

    def __init__(
        self,
        bus: can.BusABC,
        *,
        initial_joints_rad: Sequence[float] = (0.0, 0.5, -0.5, 0.0, 0.3, 0.0),
        initial_gripper_m: float = 0.02,
        feedback_hz: float = 100.0,
        low_speed_every: int = 4,
        feedback_paused: bool = False,
        estop_descent_rad_s: float = 0.0,
        rest_joints_rad: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> None:
        if len(initial_joints_rad) != p.NUM_JOINTS:
            raise ValueError(f"initial_joints_rad must have {p.NUM_JOINTS} values")
        if feedback_hz <= 0 or low_speed_every < 1 or estop_descent_rad_s < 0:
            raise ValueError("feedback_hz must be positive, low_speed_every >= 1, estop_descent_rad_s >= 0")
        if len(rest_joints_rad) != p.NUM_JOINTS:
            raise ValueError(f"rest_joints_rad must have {p.NUM_JOINTS} values")
        self._bus = bus
        self._period_s = 1.0 / feedback_hz
        self._low_speed_every = low_speed_every
        self._lock = threading.Condition()
        self.joints_rad = np.array(initial_joints_rad, dtype=np.float64)
        self.velocities_rad_s = np.zeros(p.NUM_JOINTS)
        self.gripper_m = float(initial_gripper_m)
        self.joint_targets_rad: np.ndarray | None = None
        self.gripper_target_m: float | None = None
        self.motors_enabled = [False] * p.NUM_JOINTS
        self.can_control = False
        self.speed_percent = 0
        self.estopped = False
        self.gripper_enabled = False
        self.estop_descent_rad_s = float(estop_descent_rad_s)
        self.rest_joints_rad = np.array(rest_joints_rad, dtype=np.float64)
        self.resets = 0
        self.resets_while_moving = 0
        self._received: list[p.Frame] = []
        self._feedback_paused = threading.Event()
        if feedback_paused:
            self._feedback_paused.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="simulated-piper", daemon=True)

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> SimulatedPiper:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._bus.shutdown()

    def __enter__(self) -> SimulatedPiper:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ---- test controls -----------------------------------------------------------------------
    def pause_feedback(self) -> None:
        """Stop publishing (a cut cable, a crashed arm controller); commands are still recorded."""
        self._feedback_paused.set()

    def resume_feedback(self) -> None:
        self._feedback_paused.clear()

    def received(self, ids: Sequence[int] | None = None) -> list[p.Frame]:
        """Every frame received so far (optionally only those with the given ids), in order."""
        with self._lock:
            return [f for f in self._received if ids is None or f.arbitration_id in ids]

    def wait_until(self, predicate: Callable[[SimulatedPiper], bool], timeout_s: float) -> bool:
        """Wait until ``predicate(self)`` holds; re-checked after every received frame and sim step."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not predicate(self):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._lock.wait(remaining)
            return True

    # ---- the arm -----------------------------------------------------------------------------
    def _handle(self, frame: p.Frame) -> None:
        fid, d = frame.arbitration_id, frame.data
        if fid == p.ID_MOTOR_ENABLE:
            motors = range(p.NUM_JOINTS) if d[0] == p.ALL_MOTORS else [d[0] - 1]
            for m in motors:
                if 0 <= m < p.NUM_JOINTS:
                    self.motors_enabled[m] = d[1] == p.MOTOR_FLAG_ENABLE
        elif fid == p.ID_EMERGENCY_STOP:
            if d[0] == p.ESTOP_STOP:
                self.estopped = True
                self.joint_targets_rad = None  # the firmware drops its target on e-stop
            elif d[0] == p.ESTOP_RESET:
                # ResetPiper: errors and flags cleared, motor power cut.
                self.resets += 1
                if np.any(np.abs(self.velocities_rad_s) > 1e-9):
                    self.resets_while_moving += 1
                self.estopped = False
                self.motors_enabled = [False] * p.NUM_JOINTS
                self.can_control = False
                self.gripper_enabled = False
                self.joint_targets_rad = None
                self.gripper_target_m = None
        elif fid == p.ID_MOTION_CONTROL:
            self.can_control = d[0] == p.CTRL_MODE_CAN and d[1] == p.MOVE_MODE_JOINT
            self.speed_percent = d[2]
        elif fid in p.JOINT_TARGET_IDS:
            pair = p.decode_joint_feedback(p.Frame(p.JOINT_FEEDBACK_IDS[p.JOINT_TARGET_IDS.index(fid)], d))
            if not self.estopped:
                if self.joint_targets_rad is None:
                    self.joint_targets_rad = self.joints_rad.copy()
                self.joint_targets_rad[pair.first_joint : pair.first_joint + 2] = pair.angles_rad
        elif fid == p.ID_GRIPPER_CONTROL:
            stroke = int.from_bytes(d[0:4], "big", signed=True)
            code = d[6]
            self.gripper_enabled = code in (p.GRIPPER_CODE_ENABLE, p.GRIPPER_CODE_ENABLE_CLEAR_ERROR)
            if self.gripper_enabled and not self.estopped:
                self.gripper_target_m = p.micrometres_to_m(stroke)

    def _step(self, dt_s: float) -> None:
        moving = self.can_control and not self.estopped and all(self.motors_enabled)
        if self.estopped and self.estop_descent_rad_s > 0:
            max_step = self.estop_descent_rad_s * dt_s
            delta = np.clip(self.rest_joints_rad - self.joints_rad, -max_step, max_step)
            self.joints_rad = self.joints_rad + delta
            self.velocities_rad_s = delta / dt_s if dt_s > 0 else np.zeros(p.NUM_JOINTS)
        elif moving and self.joint_targets_rad is not None:
            max_step = RATED_JOINT_SPEED_RAD_S * self.speed_percent / 100.0 * dt_s
            delta = np.clip(self.joint_targets_rad - self.joints_rad, -max_step, max_step)
            self.joints_rad = self.joints_rad + delta
            self.velocities_rad_s = delta / dt_s if dt_s > 0 else np.zeros(p.NUM_JOINTS)
        else:
            self.velocities_rad_s = np.zeros(p.NUM_JOINTS)
        if self.gripper_enabled and not self.estopped and self.gripper_target_m is not None:
            g_step = RATED_GRIPPER_SPEED_M_S * dt_s
            self.gripper_m += float(np.clip(self.gripper_target_m - self.gripper_m, -g_step, g_step))

    def _publish(self, cycle: int) -> None:
        status = p.ArmStatus(
            ctrl_mode=p.CTRL_MODE_CAN if self.can_control else 0,
            arm_status=p.ARM_STATUS_EMERGENCY_STOP if self.estopped else p.ARM_STATUS_NORMAL,
            mode_feed=p.MOVE_MODE_JOINT,
            teach_status=0,
            motion_status=0,
            trajectory_num=0,
            error_code=0,
        )
        frames = [p.encode_arm_status(status), *p.encode_joint_feedback(self.joints_rad.tolist())]
        frames.append(p.encode_gripper_feedback(self.gripper_m, 0.3 if self.gripper_enabled else 0.0))
        for j in range(p.NUM_JOINTS):
            # A made-up but signed, motion-dependent current so efforts are non-trivial.
            current = 0.2 + 0.5 * float(self.velocities_rad_s[j]) if self.motors_enabled[j] else 0.0
            frames.append(p.encode_motor_high_speed(j, float(self.velocities_rad_s[j]), current))
        if cycle % self._low_speed_every == 0:
            frames.extend(
                p.encode_motor_low_speed(j, enabled=self.motors_enabled[j]) for j in range(p.NUM_JOINTS)
            )
        for f in frames:
            try:
                self._bus.send(
                    can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
                )
            except can.CanError:
                return

    def _run(self) -> None:
        cycle = 0
        last = time.monotonic()
        next_pub = last
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_pub:
                msg = self._bus.recv(timeout=next_pub - now)
                if msg is not None and not msg.is_error_frame and len(msg.data) == p.FRAME_BYTES:
                    frame = p.Frame(msg.arbitration_id, bytes(msg.data))
                    with self._lock:
                        self._received.append(frame)
                        self._handle(frame)
                        self._lock.notify_all()
                continue
            with self._lock:
                self._step(now - last)
                last = now
                if not self._feedback_paused.is_set():
                    self._publish(cycle)
                self._lock.notify_all()
            cycle += 1
            # Deadline-based pacing: a slow cycle shortens the next wait instead of drifting.
            next_pub = max(next_pub + self._period_s, now)
