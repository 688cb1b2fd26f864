"""The gRPC adapter against a real in-process server on port 0, and the whole client end to end
(simulated Pipers, control loop, adapter) against a scripted safeguard."""

import json
from concurrent import futures

import grpc
import numpy as np
import pytest
from scripted_safeguard import EPOCH, ScriptedSafeguard

from clients.robot import protocol as p
from clients.robot.__main__ import run
from clients.robot.config import config_from_mapping
from clients.robot.control import DecisionKind
from clients.robot.piper import EmergencyStopped
from clients.robot.resume import confirmed_by_flag
from clients.robot.safeguard import SafeguardClient, SafeguardError, decision_from_proto
from clients.robot.simulated import SimulatedPiper
from rewind.api.v1 import safeguard_service_pb2 as sg
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from services.common.channel import sync_channel
from services.common.tensors import TensorError, encode_tensor

TOKEN = "robot-token"


@pytest.fixture
def safeguard():
    servicer = ScriptedSafeguard()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    sg_grpc.add_SafeguardServiceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield servicer, f"127.0.0.1:{port}"
    server.stop(grace=None)


def test_open_session_and_step_round_trip(safeguard):
    servicer, target = safeguard
    with sync_channel(target) as channel:
        client = SafeguardClient(channel, action_dim=7, token=TOKEN)
        session = client.open_session(
            robot_id="piper-1", checkpoint_db="cube", calibration="cube", mode="monitor"
        )
        assert (session.session_id, session.session_epoch) == ("s-1", EPOCH)
        state = np.arange(21, dtype=np.float32) / 100
        decision = client(Observation(state=state, step_index=0, timestamp_ns=123), 0.5)
        assert decision.kind is DecisionKind.ACT
        np.testing.assert_allclose(decision.action, state[:7])
        assert (decision.step_index, decision.session_epoch) == (0, EPOCH)
        client.close_session()
    opened = servicer.opened[0]
    assert (opened.robot_id, opened.checkpoint_db, opened.mode) == (
        "piper-1",
        "cube",
        sg.SESSION_MODE_MONITOR,
    )
    assert servicer.metadata[0]["authorization"] == f"Bearer {TOKEN}"
    step = servicer.steps[0]
    assert step.session_id == "s-1"
    assert 0 < step.deadline_ms < 500  # the server's budget leaves room for the reply
    assert step.observation.timestamp_ns == 123
    assert servicer.closed == ["s-1"]


def test_decision_validation():
    good = types_pb2.Decision(kind=types_pb2.DECISION_KIND_ACT, step_index=4, session_epoch=1)
    encode_tensor(np.zeros(7, np.float32), out=good.action)
    assert decision_from_proto(good, 7).step_index == 4
    with pytest.raises(TensorError, match="expected shape"):
        decision_from_proto(good, 14)
    with pytest.raises(SafeguardError, match="unspecified"):
        decision_from_proto(types_pb2.Decision(), 7)
    with pytest.raises(SafeguardError, match="neither a respawn plan nor an action row"):
        decision_from_proto(types_pb2.Decision(kind=types_pb2.DECISION_KIND_RESPAWN), 7)
    # A continuation step of a streamed respawn: only this step's row, as the action.
    row = types_pb2.Decision(kind=types_pb2.DECISION_KIND_RESPAWN, step_index=5, session_epoch=1)
    encode_tensor(np.full(7, 0.25, np.float32), out=row.action)
    cont = decision_from_proto(row, 7)
    assert cont.trajectory is not None
    np.testing.assert_array_equal(cont.trajectory, np.full((1, 7), 0.25, np.float32))
    nan = types_pb2.Decision(kind=types_pb2.DECISION_KIND_ACT)
    encode_tensor(np.full(7, np.nan, np.float32), out=nan.action)
    with pytest.raises(TensorError, match="NaN"):
        decision_from_proto(nan, 7)
    hold = decision_from_proto(types_pb2.Decision(kind=types_pb2.DECISION_KIND_HOLD, reason="lost state"), 7)
    assert (hold.kind, hold.reason, hold.action) == (DecisionKind.HOLD, "lost state", None)


def test_unreachable_safeguard_is_a_safeguard_error():
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    server.stop(grace=None).wait()  # a port nobody listens on any more
    with sync_channel(f"127.0.0.1:{port}") as channel:
        client = SafeguardClient(channel, action_dim=7)
        with pytest.raises(SafeguardError, match="OpenSession failed"):
            client.open_session(robot_id="r", timeout_s=0.5)


@pytest.fixture
def simulated_arms(monkeypatch):
    """The SimulatedPipers ``run(simulate=True)`` builds, kept for inspection; ``estopped`` before start."""
    made: list[SimulatedPiper] = []
    state = {"estopped": False}

    def factory(bus):
        sim = SimulatedPiper(bus)
        sim.estopped = state["estopped"]
        made.append(sim)
        return sim

    monkeypatch.setattr("clients.robot.__main__.SimulatedPiper", factory)
    return made, state


def _bimanual(target):
    return config_from_mapping(
        {
            "robot_id": "bimanual-1",
            "arms": [
                {"name": "left", "interface": "socketcan", "channel": "can_left"},
                {"name": "right", "interface": "socketcan", "channel": "can_right"},
            ],
            "control": {"rate_hz": 30, "decision_deadline_ms": 25, "feedback_timeout_ms": 500},
            "safeguard": {"target": target, "token_env": "", "checkpoint_db": "cube", "calibration": "cube"},
        }
    )


def test_the_whole_client_never_sends_a_power_cutting_frame(safeguard, simulated_arms):
    _servicer, target = safeguard
    made, _ = simulated_arms
    assert run(_bimanual(target), simulate=True, max_steps=8) == 0
    assert len(made) == 2
    for sim in made:
        assert sim.received([p.ID_MOTOR_ENABLE])  # it did drive the arms
        assert not [f for f in sim.received() if p.is_power_cutting(f)]


def test_an_estopped_arm_is_refused_without_resume_and_reset_once_with_it(safeguard, simulated_arms):
    servicer, target = safeguard
    made, state = simulated_arms
    state["estopped"] = True
    with pytest.raises(EmergencyStopped, match="--resume-estop"):
        run(_bimanual(target), simulate=True, max_steps=4)
    assert not [f for sim in made for f in sim.received() if p.is_power_cutting(f)]
    assert not [f for sim in made for f in sim.received([p.ID_MOTOR_ENABLE])]
    made.clear()
    assert run(_bimanual(target), simulate=True, max_steps=4, confirm=confirmed_by_flag) == 0
    for sim in made:
        resets = sim.received([p.ID_EMERGENCY_STOP])
        assert [f.data for f in resets] == [bytes.fromhex("0200000000000000")]
        assert sim.resets_while_moving == 0
        assert not sim.estopped
        assert all(sim.motors_enabled)
    assert len(servicer.steps) >= 1


def test_client_end_to_end_on_simulated_arms(safeguard, tmp_path):
    servicer, target = safeguard
    config = {
        "robot_id": "bimanual-1",
        "arms": [
            {"name": "left", "interface": "socketcan", "channel": "can_left"},
            {"name": "right", "interface": "socketcan", "channel": "can_right"},
        ],
        "control": {"rate_hz": 30, "decision_deadline_ms": 25},
        "safeguard": {"target": target, "token_env": "", "checkpoint_db": "cube", "calibration": "cube"},
    }
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(config))
    assert run(config_from_mapping(json.loads(path.read_text())), simulate=True, max_steps=8) == 0
    assert len(servicer.opened) == 1
    assert servicer.closed == ["s-1"]
    steps = [s.observation.step_index for s in servicer.steps]
    assert len(steps) >= 2
    assert steps == sorted(steps)
    assert len(set(steps)) == len(steps)
    assert all(tuple(s.observation.state.shape) == (42,) for s in servicer.steps)


def test_dropped_safeguard_connection_makes_the_loop_hold(rig):
    from clients.robot.config import ControlConfig
    from clients.robot.control import ControlLoop, HoldReason, Outcome

    servicer = ScriptedSafeguard()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    sg_grpc.add_SafeguardServiceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    rig.arm.enable(5.0)
    assert rig.bus.wait_for(lambda s: s.motor_stamp_s is not None, 5.0) is not None
    with sync_channel(f"127.0.0.1:{port}") as channel:
        client = SafeguardClient(channel, action_dim=7)
        session = client.open_session(robot_id="r")
        config = ControlConfig(rate_hz=10, decision_deadline_ms=90, feedback_timeout_ms=500)
        loop = ControlLoop([rig.arm], client, session_epoch=session.session_epoch, config=config)
        try:
            assert loop.tick().outcome is Outcome.ACT
            server.stop(grace=None).wait()
            report = loop.tick()
        finally:
            loop.close()
    assert report.hold_reason in (HoldReason.DECIDER_ERROR, HoldReason.DEADLINE_MISSED)
    np.testing.assert_array_equal(report.commands[0].joints_rad, report.feedback[0].positions_rad)


def test_open_session_sends_the_config_overrides_with_their_types(safeguard):
    servicer, target = safeguard
    overrides = [("preset", "paper"), ("peak_gap_s", 0.5), ("max_respawns", 3), ("intervene", False)]
    with sync_channel(target) as channel:
        client = SafeguardClient(channel, action_dim=7, token=TOKEN)
        client.open_session(
            robot_id="piper-1", checkpoint_db="cube", calibration="cube", config_overrides=overrides
        )
        client.close_session()
    sent = [
        (o.key, o.WhichOneof("value"), getattr(o, o.WhichOneof("value")))
        for o in servicer.opened[0].config_overrides
    ]
    assert sent == [
        ("preset", "string_value", "paper"),
        ("peak_gap_s", "number_value", 0.5),
        ("max_respawns", "int_value", 3),
        ("intervene", "bool_value", False),
    ]
