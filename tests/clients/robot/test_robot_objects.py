"""Object state from a tracker: the UDP receiver on a real socket, robot.yaml's objects section,
the observation check, the loop holding without a fresh estimate, and what Step carries."""

import json
import logging
import re
import socket
import threading
import time
from concurrent import futures
from contextlib import contextmanager

import grpc
import numpy as np
import pytest
from scripted_safeguard import ScriptedSafeguard
from stack_helpers import MID_POSE, arm_names, make_policy, running_services, stage_session_artifacts

from clients.robot.__main__ import run
from clients.robot.config import ConfigError, ControlConfig, config_from_mapping, load_config
from clients.robot.control import ControlLoop, Decision, DecisionKind, HoldReason, Outcome
from clients.robot.mapping import MappingError, PolicyInputs, observation_layout
from clients.robot.objects import ObjectStateReceiver, encode_estimate, send_estimate
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.model_settings import ModelSettings
from rewind.observation import Observation
from rewind.policies.spec import read_spec
from services.common.tensors import decode_tensor

CUBE = ("cube_x", "cube_y", "cube_z")


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def receiver():
    clock = Clock()
    with ObjectStateReceiver("127.0.0.1", 0, 3, max_age_s=0.1, clock=clock) as r:
        yield r, clock


def _wait_for(r, received, timeout=5.0):
    end = time.monotonic() + timeout
    while r.stats.received < received and time.monotonic() < end:
        time.sleep(0.005)
    assert r.stats.received >= received


def test_the_latest_estimate_over_udp_until_it_is_too_old(receiver):
    r, clock = receiver
    assert r.latest() is None  # nothing yet
    assert r.age_s() is None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        send_estimate(tx, r.address, 1, [0.1, 0.2, 0.03])
        _wait_for(r, 1)
        np.testing.assert_array_equal(r.latest(), np.float32([0.1, 0.2, 0.03]))
        clock.t += 0.1
        assert r.latest() is not None  # exactly max_age old: still an estimate
        clock.t += 0.001
        assert r.latest() is None  # older: none, not where the cube used to be
        send_estimate(tx, r.address, 2, [0.4, 0.5, 0.06])
        _wait_for(r, 2)
    np.testing.assert_array_equal(r.latest(), np.float32([0.4, 0.5, 0.06]))
    got = r.latest()
    got[0] = 9.0  # a copy: the caller cannot change the receiver's estimate
    assert r.latest()[0] == np.float32(0.4)


def test_malformed_and_stale_datagrams_are_dropped_and_counted(receiver):
    r, clock = receiver
    assert r.accept(encode_estimate(10, [1.0, 2.0, 3.0]))
    assert not r.accept(encode_estimate(11, [1.0, 2.0]))  # two values, not three
    assert not r.accept(b"XXXX" + encode_estimate(11, [1.0, 2.0, 3.0])[4:])
    assert not r.accept(encode_estimate(11, [1.0, np.nan, 3.0]))
    assert not r.accept(encode_estimate(9, [7.0, 7.0, 7.0]))  # behind the latest
    assert not r.accept(encode_estimate(10, [7.0, 7.0, 7.0]))  # the same one again
    s = r.stats
    assert (s.received, s.wrong_size, s.wrong_magic, s.not_finite, s.out_of_order) == (1, 1, 1, 1, 2)
    np.testing.assert_array_equal(r.latest(), np.float32([1.0, 2.0, 3.0]))  # unchanged
    clock.t += 1.0  # the tracker paused and restarted: its first estimate counts, whatever its number
    assert r.accept(encode_estimate(2**32 - 1, [4.0, 4.0, 4.0]))
    assert r.accept(encode_estimate(2**32, [5.0, 5.0, 5.0]))  # wraps to 0: after 2**32 - 1
    assert not r.accept(encode_estimate(2**32 - 2, [6.0, 6.0, 6.0]))
    assert r.latest()[0] == 5.0


def test_a_taken_port_is_one_clear_error():
    with (
        ObjectStateReceiver("127.0.0.1", 0, 3, max_age_s=0.1) as first,
        pytest.raises(OSError, match=r"objects.listen 127\.0\.0\.1:\d+: cannot listen there"),
    ):
        ObjectStateReceiver("127.0.0.1", first.address[1], 3, max_age_s=0.1)


def _robot(**extra):
    return config_from_mapping({"robot_id": "r", "arms": [{"name": "a", "channel": "can0"}], **extra})


@pytest.mark.parametrize(
    ("objects", "match"),
    [
        ({"listen": "5600", "names": list(CUBE)}, "host:port"),
        ({"listen": "127.0.0.1:70000", "names": list(CUBE)}, "host:port"),
        ({"listen": "127.0.0.1:5600", "names": []}, "non-empty list"),
        ({"listen": "127.0.0.1:5600", "names": ["x", "x"]}, "twice"),
        ({"listen": "127.0.0.1:5600", "names": list(CUBE), "max_age_ms": 0}, "positive"),
        ({"listen": "127.0.0.1:5600", "names": list(CUBE), "rate": 30}, "unknown key"),
    ],
)
def test_bad_objects_sections_are_clear_errors(objects, match):
    with pytest.raises(ConfigError, match=match):
        _robot(objects=objects)


def _scene_settings(path, digest=""):
    ModelSettings(
        overrides={"respawn_target": "ladder", "scene_match_m": 0.035}, scene_frame="objects",
        policy_digest=digest,
    ).save(path)  # fmt: skip
    return path


def test_settings_with_a_scene_frame_take_their_scene_from_the_tracker(tmp_path):
    _scene_settings(tmp_path / "scene.json")
    base = "robot_id: r\narms: [{name: a, channel: can0}]\nsafeguard: {settings: scene.json}\n"
    (tmp_path / "no_tracker.yaml").write_text(base)
    with pytest.raises(ConfigError, match=r"needs a scene each step .* add an objects section"):
        load_config(tmp_path / "no_tracker.yaml")
    (tmp_path / "no_points.yaml").write_text(
        base + "objects: {listen: '127.0.0.1:5600', names: [cube_qw, cube_qx]}\n"
    )
    with pytest.raises(ConfigError, match=r"objects\.names cannot make the scene"):
        load_config(tmp_path / "no_points.yaml")
    (tmp_path / "robot.yaml").write_text(
        base + "objects: {listen: '127.0.0.1:5600', names: [cube_x, cube_y, cube_z, cube_qw]}\n"
    )
    config = load_config(tmp_path / "robot.yaml")
    scene = config.scene()
    assert scene is not None
    obs = Observation(state=np.zeros(7, np.float32), environment_state=np.float32([0.1, -0.2, 0.03, 1.0]))
    np.testing.assert_allclose(scene(obs), [0.1, -0.2, 0.03])  # the cube's point, orientation left out
    assert _robot().scene() is None
    # The session's scene detector reads one frame: the settings' must agree with it.
    with pytest.raises(
        ConfigError, match=r"scene frame 'objects', but the session's calibration scores scenes in 'world'"
    ):
        config.scene("world")
    assert config.scene("objects") is not None


def test_a_scene_detector_gets_its_scene_from_the_tracker_in_the_frame_the_session_names():
    cube = {"listen": "127.0.0.1:5600", "names": ["cube_x", "cube_y", "cube_z"]}
    tracked = _robot(objects=cube)
    assert tracked.scene() is None  # nothing reads a scene
    scene = tracked.scene("world")  # OpenSessionResponse.scene_frame
    assert scene is not None
    obs = Observation(state=np.zeros(7, np.float32), environment_state=np.float32([0.1, -0.2, 0.03]))
    np.testing.assert_allclose(scene(obs), [0.1, -0.2, 0.03])
    assert _robot().scene("world") is None  # no tracker: the detector gets no scene (the client warns)
    flat = _robot(objects={"listen": "127.0.0.1:5600", "names": ["cube_qw"]})
    with pytest.raises(ConfigError, match=r"objects\.names cannot make the 'world' scene the session reads"):
        flat.scene("world")


def _policy(env):
    joints = arm_names(["pos"])
    return PolicyInputs(
        policy_id="p", digest="d" * 64, state_names=joints, action_names=joints, environment_state_size=env,
        cameras=(), position_indices=tuple(range(7)), chunk_size=8, feature_dim=16, control_hz=30.0,
    )  # fmt: skip


def test_an_environment_state_policy_needs_objects_of_its_size():
    positions = {"state": "positions"}
    with pytest.raises(MappingError, match=r"reads environment_state \(3 values .* add an objects section"):
        observation_layout(_robot(observation=positions), _policy(3))
    two = {"listen": "127.0.0.1:5600", "names": ["cube_x", "cube_y"]}
    with pytest.raises(MappingError, match=r"reads 3 environment_state values, objects.names lists 2"):
        observation_layout(_robot(observation=positions, objects=two), _policy(3))
    three = {"listen": "127.0.0.1:5600", "names": list(CUBE)}
    assert observation_layout(_robot(observation=positions, objects=three), _policy(3)).environment_state
    assert not observation_layout(_robot(observation=positions, objects=three), _policy(0)).environment_state


class FixedObjects:
    """An object source whose estimate the test sets (None: none fresh)."""

    max_age_s = 0.1

    def __init__(self) -> None:
        self.values = None

    def latest(self, now=None):
        return None if self.values is None else self.values.copy()

    def age_s(self, now=None):
        return None if self.values is None else 0.0


def test_the_loop_holds_without_a_fresh_estimate_and_sends_it_with_one(rig):
    rig.arm.enable(5.0)
    assert rig.bus.wait_for(lambda s: s.motor_stamp_s is not None, 5.0) is not None
    seen = []

    def decide(obs, _deadline_s):
        seen.append(obs)
        return Decision(DecisionKind.ACT, obs.step_index, 1, action=obs.state[:7].copy())

    objects = FixedObjects()
    config = ControlConfig(rate_hz=10.0, decision_deadline_ms=90.0, feedback_timeout_ms=500.0)
    loop = ControlLoop([rig.arm], decide, session_epoch=1, config=config, objects=objects)
    try:
        held = loop.tick()
        assert (held.outcome, held.hold_reason) == (Outcome.HOLD, HoldReason.OBJECTS_LOST)
        assert "none received yet" in held.detail
        assert not seen  # no observation went out: the policy never acts without the objects
        assert held.commands  # the arm was told to hold where it is
        objects.values = np.float32([0.1, 0.2, 0.03])
        report = loop.tick()
        assert report.outcome is Outcome.ACT
        np.testing.assert_array_equal(seen[0].environment_state, objects.values)
        assert seen[0].step_index == 0  # the held tick did not use up a step
    finally:
        loop.close()


def test_step_requests_carry_the_environment_state_and_the_scene(tmp_path):
    class EnvStatePolicy(ScriptedSafeguard):
        def OpenSession(self, request, context):
            resp = super().OpenSession(request, context)
            resp.policy.observation_spec.environment_state_size = 3
            return resp

    servicer = EnvStatePolicy()
    _run_on_scripted_safeguard(servicer, settings=str(_scene_settings(tmp_path / "s.json", "abc")))
    assert servicer.steps, "the tracker's estimates never arrived: every tick held"
    for step in servicer.steps:
        env = decode_tensor(step.observation.environment_state, dtype=np.float32, shape=(3,))
        scene = decode_tensor(step.scene, dtype=np.float32, shape=(3,))
        np.testing.assert_array_equal(env, scene)  # the objects frame of one cube: its point
        assert env[0] == np.float32(0.25)
        assert env[2] == np.float32(0.02)
    assert len({float(decode_tensor(s.scene, dtype=np.float32)[1]) for s in servicer.steps}) > 1  # live
    opened = servicer.opened[0]
    assert {o.key for o in opened.config_overrides} == {"respawn_target", "scene_match_m"}


def test_the_scene_goes_out_every_step_when_the_sessions_scene_detector_reads_it(tmp_path):
    """No settings: the safeguard's OpenSessionResponse names the frame its scene detector reads,
    and the client sends the tracker's points in it every step."""

    class SceneDetector(ScriptedSafeguard):
        def OpenSession(self, request, context):
            resp = super().OpenSession(request, context)
            resp.scene_frame = "world"
            return resp

    servicer = SceneDetector()
    _run_on_scripted_safeguard(servicer)
    assert servicer.steps, "the tracker's estimates never arrived: every tick held"
    for step in servicer.steps:
        scene = decode_tensor(step.scene, dtype=np.float32, shape=(3,))
        assert scene[0] == np.float32(0.25)
        assert not step.observation.HasField("environment_state")  # the policy reads none
    assert len({float(decode_tensor(s.scene, dtype=np.float32)[1]) for s in servicer.steps}) > 1  # live
    assert not servicer.opened[0].config_overrides


def _run_on_scripted_safeguard(servicer, **safeguard):
    """40 simulated ticks of a bimanual robot client on ``servicer`` (port 0), with a tracker
    sending the cube; ``safeguard``: extra keys of the config's safeguard section."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    sg_grpc.add_SafeguardServiceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    tracker_port = _free_udp_port()
    config = config_from_mapping(
        {
            "robot_id": "bimanual-1",
            "arms": [{"name": "left", "channel": "can_left"}, {"name": "right", "channel": "can_right"}],
            "control": {"rate_hz": 30, "decision_deadline_ms": 25, "feedback_timeout_ms": 500},
            "safeguard": {"target": f"127.0.0.1:{port}", "token_env": "", "checkpoint_db": "cube",
                          "calibration": "cube", **safeguard},
            "objects": {"listen": f"127.0.0.1:{tracker_port}", "names": list(CUBE), "max_age_ms": 500},
        }
    )  # fmt: skip
    try:
        with _tracking(tracker_port):
            assert run(config, simulate=True, max_steps=40) == 0
    finally:
        server.stop(grace=None)


def _free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def _tracking(port):
    """A tracker at 60 Hz on a thread while the block runs: the cube at x 0.25, z 0.02, sliding along y."""
    stop = threading.Event()

    def track():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            seq = 0
            while not stop.is_set():
                seq += 1
                send_estimate(tx, ("127.0.0.1", port), seq, [0.25, 0.001 * seq, 0.02])
                stop.wait(1 / 60)

    thread = threading.Thread(target=track, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def test_an_environment_state_policy_runs_on_the_real_services(tmp_path, caplog):
    """The inference service refuses a step without the environment state this policy reads, and
    the safeguard one whose scene is malformed: every tick acting means both arrived as they must."""
    hz = 4.0
    policy = make_policy(
        tmp_path / "policy_env", state_names=arm_names(["pos"]), action_names=arm_names(["pos"]),
        position_indices=range(7), environment_state_dim=3, control_hz=hz, action_mean=MID_POSE,
    )  # fmt: skip
    stage_session_artifacts(tmp_path / "artifacts", policy)
    digest = read_spec(policy).digest
    tracker_port = _free_udp_port()
    with running_services(policy, tmp_path / "artifacts") as services:
        path = tmp_path / "robot.json"
        path.write_text(
            json.dumps(
                {
                    "robot_id": "piper-test",
                    "arms": [{"name": "left", "channel": "can0", "speed_percent": 20}],
                    "observation": {"state": "positions"},
                    "control": {"rate_hz": hz, "decision_deadline_ms": 240, "feedback_timeout_ms": 500},
                    "safeguard": {"target": services.safeguard, "token_env": "", "checkpoint_db": "db",
                                  "calibration": "cal", "settings": str(_scene_settings(tmp_path / "s.json", digest))},
                    "objects": {"listen": f"127.0.0.1:{tracker_port}", "names": list(CUBE), "max_age_ms": 500},
                }
            )
        )  # fmt: skip
        with _tracking(tracker_port), caplog.at_level(logging.INFO):
            assert run(load_config(path), simulate=True, max_steps=12) == 0
    (summary,) = [r.getMessage() for r in caplog.records if r.getMessage().startswith("stopped after")]
    ticks, acts = (int(x) for x in re.match(r"stopped after (\d+) ticks: (\d+) act", summary).groups())
    assert ticks == 12
    assert acts >= 10, summary  # a slow first decision may hold a tick or two, nothing else
    assert "decider_error" not in summary, summary
    assert "objects_lost" not in summary, summary


def test_the_stand_in_tracker_sends_what_a_receiver_takes_and_refuses_bad_input(capsys):
    from clients.robot.objects import main as objects_main

    with ObjectStateReceiver("127.0.0.1", 0, 3, max_age_s=5.0) as r:
        host, port = r.address
        assert objects_main(["send", "--to", f"{host}:{port}", "--values", "0.25,-0.1,0.02", "--count", "3",
                             "--rate", "200"]) == 0  # fmt: skip
        _wait_for(r, 3)
        np.testing.assert_array_equal(r.latest(), np.float32([0.25, -0.1, 0.02]))
    for bad, message in (
        (["send", "--to", "5600", "--values", "1"], "not host:port"),
        (["send", "--to", "127.0.0.1:5600", "--values", "1,x"], "comma-separated numbers"),
        (["send", "--to", "127.0.0.1:5600", "--values", "1,nan"], "finite"),
        (["send", "--to", "127.0.0.1:5600", "--values", "1", "--rate", "0"], "--rate must be positive"),
    ):
        assert objects_main(bad) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert message in err


def test_listen_prints_the_estimates_it_receives(capsys):
    from clients.robot.objects import main as objects_main

    port = _free_udp_port()
    with _tracking(port):
        assert objects_main(["listen", "--at", f"127.0.0.1:{port}", "--size", "3", "--count", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    assert all(line.split()[0] == "0.2500" and line.split()[2] == "0.0200" for line in lines)
