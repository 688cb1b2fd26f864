"""Leaving an emergency stop: the power-cutting reset only for an arm at rest, after confirmation.

The vendor semantics the frames are checked against (piper_sdk): 0x150 is ``MotionCtrl_1``
(byte 0 emergency stop 0x01 / "resume" 0x02, byte 1 trajectory command, byte 2 drag-teach
command, all 0 here); ``ResetPiper()`` sends ``MotionCtrl_1(0x02, 0, 0)`` and cuts motor power;
after a stop the arm is reset and re-enabled twice (0x471 ``07 02``, ``EnableArm(7)``).
"""

import ast
import inspect
import io
import json
from pathlib import Path

import numpy as np
import pytest

from clients.robot import protocol as p
from clients.robot.resume import (
    RestCriteria,
    ResumeRefused,
    confirm_on_terminal,
    confirmed_by_flag,
    observe_rest,
    resume_from_emergency_stop,
)

TIMEOUT_S = 5.0
# Generous feedback gaps: the machine running the tests may be loaded.
CRITERIA = RestCriteria(window_s=0.5, feedback_timeout_s=1.0)
RESET_BYTES = bytes.fromhex("0200000000000000")  # MotionCtrl_1(0x02, 0x00, 0x00) == ResetPiper()
CLIENTS = Path(__file__).resolve().parents[3] / "clients"


def reset_frames(sim):
    return [f for f in sim.received([p.ID_EMERGENCY_STOP]) if p.is_power_cutting(f)]


class Recorder:
    """A confirmation that answers ``answer`` and records how many frames the arm had seen."""

    def __init__(self, sim, answer=True, then=None):
        self.sim, self.answer, self.then = sim, answer, then
        self.calls = []

    def __call__(self, obs):
        self.calls.append((obs, len(self.sim.received())))
        if self.then is not None:
            self.then()
        return self.answer


def stop_and_settle(rig):
    """An arm stopped by another program before this one started, lying still."""
    with rig.sim._lock:
        rig.sim.estopped = True
    assert rig.bus.wait_for(lambda s: s.in_emergency_stop, TIMEOUT_S) is not None


def test_the_protocol_module_cannot_encode_a_power_cutting_frame():
    made = [
        p.encode_emergency_stop(),
        p.encode_motion_control(0),
        p.encode_motion_control(100),
        *p.encode_joint_targets([0.1] * 6),
        p.encode_gripper(0.03, 1.0),
        p.encode_gripper(0.03, 1.0, clear_error=True),
        *(p.encode_motor_enable(m) for m in range(1, 8)),
    ]
    encoders = {name for name, _ in inspect.getmembers(p, inspect.isfunction) if name.startswith("encode_")}
    # Every command encoder is exercised above (the rest encode feedback, the arm's side).
    feedback = {
        n
        for n in encoders
        if n.startswith(
            ("encode_arm_status", "encode_joint_feedback", "encode_gripper_feedback", "encode_motor_")
        )
    }
    assert encoders - feedback - {"encode_motor_enable"} == {
        "encode_emergency_stop",
        "encode_motion_control",
        "encode_joint_targets",
        "encode_gripper",
    }
    assert not [f for f in made if p.is_power_cutting(f)]
    assert p.encode_emergency_stop().data == bytes.fromhex("0100000000000000")  # MotionCtrl_1(0x01, 0, 0)
    assert p.is_power_cutting(p.Frame(p.ID_EMERGENCY_STOP, RESET_BYTES))


def _mentions(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            names.add(node.attr)
        elif isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Constant) and node.value == p.ID_EMERGENCY_STOP and type(node.value) is int:
            names.add("0x150")
    return names


def test_only_the_resume_module_can_build_the_reset_frame():
    """No client module but resume.py (and the codec defining the IDs, and the simulated arm that
    receives them) names the 0x150 frame or its reset value; resume.py builds it in one place."""
    allowed = {"protocol.py", "resume.py", "simulated.py"}
    reset_names = {"ESTOP_RESET", "ID_EMERGENCY_STOP", "0x150"}
    offenders = {}
    for path in sorted(CLIENTS.rglob("*.py")):
        hits = _mentions(ast.parse(path.read_text())) & reset_names
        if hits and path.name not in allowed:
            offenders[str(path.relative_to(CLIENTS))] = sorted(hits)
    assert not offenders
    resume_src = (CLIENTS / "robot" / "resume.py").read_text()
    builders = [
        node.name
        for node in ast.walk(ast.parse(resume_src))
        if isinstance(node, ast.FunctionDef) and "ESTOP_RESET" in _mentions(node)
    ]
    assert builders == ["_reset_frame"]


def test_resume_sends_the_vendor_sequence_after_confirmation(rig):
    stop_and_settle(rig)
    before = rig.arm.feedback().positions_rad.copy()
    confirm = Recorder(rig.sim)
    fb = resume_from_emergency_stop(rig.arm, confirm, timeout_s=TIMEOUT_S, criteria=CRITERIA)
    rig.resets_expected = 1
    assert fb.all_enabled
    assert not fb.in_emergency_stop
    assert rig.sim.wait_until(
        lambda s: not s.estopped and all(s.motors_enabled) and s.gripper_enabled, TIMEOUT_S
    )

    obs, seen_at_confirm = confirm.calls[0]
    assert len(confirm.calls) == 1
    assert obs.at_rest
    assert obs.arm == "left"
    np.testing.assert_allclose(obs.positions_rad, before, atol=1e-5)
    sent = rig.sim.received()
    assert not [f for f in sent[:seen_at_confirm] if f.arbitration_id == p.ID_EMERGENCY_STOP]
    resets = [i for i, f in enumerate(sent) if f.arbitration_id == p.ID_EMERGENCY_STOP]
    assert len(resets) == 1
    i = resets[0]
    assert sent[i].data == RESET_BYTES  # e-stop byte 0x02, no trajectory / drag-teach command
    assert not [f for f in sent[:i] if f.arbitration_id == p.ID_MOTOR_ENABLE]  # nothing enabled before it
    after = sent[i + 1 :]
    ids = [f.arbitration_id for f in after]
    # Then: CAN control + MOVE J, "stay where you are" targets, the motors enabled twice, the gripper.
    assert ids[0] == p.ID_MOTION_CONTROL
    assert after[0].data[:2] == bytes([p.CTRL_MODE_CAN, p.MOVE_MODE_JOINT])
    first_enable = ids.index(p.ID_MOTOR_ENABLE)
    targets = [f.data for f in after[:first_enable] if f.arbitration_id in p.JOINT_TARGET_IDS]
    assert targets == [f.data for f in p.encode_joint_targets(before.tolist())]
    enables = [f for f in after if f.arbitration_id == p.ID_MOTOR_ENABLE]
    assert len(enables) >= 2
    assert {f.data for f in enables} == {bytes.fromhex("0702000000000000")}
    assert any(f.arbitration_id == p.ID_GRIPPER_CONTROL and f.data[6] == p.GRIPPER_CODE_ENABLE for f in after)
    # Resuming did not move the arm.
    np.testing.assert_allclose(rig.arm.feedback().positions_rad, before, atol=1e-4)


def test_a_sinking_arm_is_refused_until_it_rests(rig_factory):
    rig = rig_factory("sinking", estop_descent_rad_s=0.3)
    rig.arm.enable(TIMEOUT_S)
    rig.arm.emergency_stop()  # the firmware's damped stop: the arm sinks toward its rest pose
    assert rig.sim.wait_until(lambda s: s.estopped, TIMEOUT_S)
    assert rig.bus.wait_for(
        lambda s: s.in_emergency_stop and np.max(np.abs(s.velocities_rad_s)) > 0.1, TIMEOUT_S
    )
    confirm = Recorder(rig.sim)
    with pytest.raises(ResumeRefused, match=r"not at rest \(a joint moves at"):
        resume_from_emergency_stop(rig.arm, confirm, timeout_s=TIMEOUT_S, criteria=CRITERIA)
    assert not confirm.calls  # the operator is not even asked
    assert not reset_frames(rig.sim)
    # Once it lies on its rest pose (and says so), the same request goes through.
    assert rig.sim.wait_until(lambda s: np.allclose(s.joints_rad, s.rest_joints_rad), 10.0)
    assert rig.bus.wait_for(lambda s: not np.any(s.velocities_rad_s), TIMEOUT_S) is not None
    resume_from_emergency_stop(rig.arm, confirm, timeout_s=TIMEOUT_S, criteria=CRITERIA)
    rig.resets_expected = 1
    assert len(confirm.calls) == 1
    assert rig.sim.wait_until(lambda s: not s.estopped and all(s.motors_enabled), TIMEOUT_S)


def test_observe_rest_reads_motion_from_the_arm(rig_factory):
    rig = rig_factory("observe", estop_descent_rad_s=0.3)
    stop_and_settle(rig)  # stopped away from its rest pose: it starts sinking
    moving = observe_rest(rig.arm, CRITERIA)
    assert not moving.at_rest
    assert moving.max_speed_rad_s > 0.1
    assert rig.sim.wait_until(lambda s: np.allclose(s.joints_rad, s.rest_joints_rad), 10.0)
    assert rig.bus.wait_for(lambda s: not np.any(s.velocities_rad_s), TIMEOUT_S) is not None
    still = observe_rest(rig.arm, CRITERIA)
    assert still.at_rest, still.reason
    assert still.samples >= 2
    assert still.max_speed_rad_s == 0.0
    assert still.max_travel_rad == 0.0


def test_no_confirmation_no_reset(rig):
    stop_and_settle(rig)
    confirm = Recorder(rig.sim, answer=False)
    with pytest.raises(ResumeRefused, match="did not confirm"):
        resume_from_emergency_stop(rig.arm, confirm, timeout_s=TIMEOUT_S, criteria=CRITERIA)
    assert len(confirm.calls) == 1
    assert not reset_frames(rig.sim)
    assert not rig.sim.received([p.ID_MOTOR_ENABLE])
    assert rig.sim.estopped


def test_an_arm_moved_while_the_operator_decided_is_refused(rig):
    stop_and_settle(rig)

    def nudge():  # someone pushes the arm while the prompt is open
        with rig.sim._lock:
            rig.sim.joints_rad = rig.sim.joints_rad + 0.05

    confirm = Recorder(rig.sim, then=nudge)
    with pytest.raises(ResumeRefused, match="not at rest any more"):
        resume_from_emergency_stop(rig.arm, confirm, timeout_s=TIMEOUT_S, criteria=CRITERIA)
    assert not reset_frames(rig.sim)


def test_an_arm_not_in_emergency_stop_is_never_reset(rig):
    rig.arm.enable(TIMEOUT_S)
    confirm = Recorder(rig.sim)
    with pytest.raises(ResumeRefused, match="not in an emergency stop"):
        resume_from_emergency_stop(rig.arm, confirm, timeout_s=TIMEOUT_S, criteria=CRITERIA)
    assert not confirm.calls
    assert not reset_frames(rig.sim)


def test_lost_feedback_is_not_rest(rig):
    stop_and_settle(rig)
    rig.sim.pause_feedback()  # a silent arm is not a still arm
    with pytest.raises(ResumeRefused, match="not at rest"):
        resume_from_emergency_stop(
            rig.arm,
            Recorder(rig.sim),
            timeout_s=TIMEOUT_S,
            criteria=RestCriteria(window_s=0.5, feedback_timeout_s=0.3),
        )
    assert not reset_frames(rig.sim)


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_terminal_confirmation_wants_the_typed_phrase(rig):
    stop_and_settle(rig)
    obs = observe_rest(rig.arm, CRITERIA)
    out = io.StringIO()
    assert confirm_on_terminal(FakeTerminal("supported left\n"), out)(obs)
    assert "CUTS MOTOR POWER" in out.getvalue()
    assert "type 'supported left'" in out.getvalue()
    assert not confirm_on_terminal(FakeTerminal("yes\n"), io.StringIO())(obs)
    assert not confirm_on_terminal(FakeTerminal(""), io.StringIO())(obs)  # end of input
    with pytest.raises(ResumeRefused, match="not a terminal"):
        confirm_on_terminal(io.StringIO("supported left\n"), io.StringIO())
    assert confirmed_by_flag(obs)


def _config(tmp_path, target="127.0.0.1:1"):
    path = tmp_path / "robot.json"
    path.write_text(
        json.dumps(
            {
                "robot_id": "r",
                "arms": [{"name": "left", "interface": "socketcan", "channel": "rewind-no-such-can"}],
                "safeguard": {"target": target, "token_env": ""},
            }
        )
    )
    return path


def test_cli_refuses_resume_without_a_terminal_or_the_flag(tmp_path, monkeypatch, caplog):
    from clients.robot.__main__ import main

    monkeypatch.setattr("sys.stdin", io.StringIO("supported left\n"))
    assert main(["--config", str(_config(tmp_path)), "--resume-estop"]) == 2
    assert "not a terminal" in caplog.text
    assert "--confirm-arm-supported" in caplog.text
    assert "cannot open" not in caplog.text  # refused before any bus was opened


def test_cli_confirmation_flag_needs_resume(tmp_path, caplog):
    from clients.robot.__main__ import main

    assert main(["--config", str(_config(tmp_path)), "--confirm-arm-supported"]) == 2
    assert "only goes with --resume-estop" in caplog.text
