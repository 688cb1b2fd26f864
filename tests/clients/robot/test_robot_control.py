"""The control loop against simulated Pipers: act, respawn, and every way of ending up in hold."""

import threading
import time

import numpy as np
import pytest

from clients.robot import protocol as p
from clients.robot.config import ControlConfig
from clients.robot.control import ControlLoop, Decision, DecisionKind, HoldReason, Outcome

EPOCH = 3
# A generous deadline for the tests that expect a decision (a loaded CI machine has jitter); the
# deadline tests block decide() on an event, so its value does not matter to them.
CONFIG = ControlConfig(rate_hz=10.0, decision_deadline_ms=90.0, feedback_timeout_ms=500.0)
WAIT_S = 5.0


def act(obs, action, *, epoch=EPOCH, step=None):
    return Decision(
        DecisionKind.ACT,
        step_index=obs.step_index if step is None else step,
        session_epoch=epoch,
        action=np.asarray(action, dtype=np.float32),
    )


def fresh(rig):
    """Enable the arm and wait for complete feedback (positions and motor info)."""
    rig.arm.enable(WAIT_S)
    assert rig.bus.wait_for(lambda s: s.motor_stamp_s is not None, WAIT_S) is not None


def assert_wire_targets(sim, expected):
    """The simulated arm (on its own thread) ends up having received ``expected`` as its last targets."""
    ok = sim.wait_until(lambda s: np.allclose(_last_targets(s), expected, atol=2e-5), WAIT_S)
    assert ok, f"last targets on the wire {_last_targets(sim)}, expected {expected}"


def assert_holds_measured(report, rig=None):
    assert report.outcome is Outcome.HOLD
    for cmd, fb in zip(report.commands, report.feedback, strict=True):
        np.testing.assert_array_equal(cmd.joints_rad, fb.positions_rad)
        assert cmd.gripper_m <= fb.gripper_m
    if rig is not None:
        assert_wire_targets(rig.sim, report.feedback[0].positions_rad)


def _last_targets(sim):
    frames = sim.received(p.JOINT_TARGET_IDS)[-3:]
    if len(frames) < 3:
        return np.full(6, np.nan)
    return np.array(
        [
            a
            for f in frames
            for a in p.decode_joint_feedback(p.Frame(f.arbitration_id + 0x150, f.data)).angles_rad
        ]
    )


@pytest.fixture
def make_loop():
    loops = []

    def factory(arms, decide, **kwargs):
        kwargs.setdefault("config", CONFIG)
        loop = ControlLoop(arms, decide, session_epoch=EPOCH, **kwargs)
        loops.append(loop)
        return loop

    yield factory
    for loop in loops:
        loop.close()


def test_act_executes_the_action_and_sends_the_sim_state_layout(rig, make_loop):
    fresh(rig)
    seen = []
    target = [0.1, 0.6, -0.4, 0.05, 0.25, -0.05, 0.03]

    def decide(obs, deadline_s):
        seen.append((obs, deadline_s))
        return act(obs, target)

    loop = make_loop([rig.arm], decide)
    r0, r1 = loop.tick(), loop.tick()
    assert (r0.outcome, r1.outcome) == (Outcome.ACT, Outcome.ACT)
    assert [o.step_index for o, _ in seen] == [0, 1]
    assert seen[0][1] == pytest.approx(0.09)
    obs = seen[0][0]
    assert obs.state.shape == (21,)
    assert obs.state.dtype == np.float32
    np.testing.assert_allclose(obs.state[:7], [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02], atol=1e-4)
    np.testing.assert_allclose(r1.commands[0].joints_rad, target[:6], atol=1e-6)
    assert_wire_targets(rig.sim, target[:6])
    assert rig.sim.wait_until(lambda s: np.allclose(s.joints_rad, target[:6], atol=1e-3), WAIT_S)


def test_bimanual_observation_is_left_then_right_and_the_action_is_split(two_rigs, make_loop):
    left, right = two_rigs
    fresh(left)
    fresh(right)
    seen = []
    action = [0.1, 0.6, -0.4, 0.0, 0.2, 0.0, 0.01, -0.1, 1.1, -0.9, 0.0, -0.2, 0.3, 0.06]

    def decide(obs, _deadline_s):
        seen.append(obs)
        return act(obs, action)

    report = make_loop([left.arm, right.arm], decide).tick()
    assert report.outcome is Outcome.ACT
    state = seen[0].state
    assert state.shape == (42,)
    np.testing.assert_allclose(state[0:7], [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02], atol=1e-4)
    np.testing.assert_allclose(state[21:28], [0.2, 1.0, -1.0, 0.1, -0.3, 0.4, 0.05], atol=1e-4)
    assert_wire_targets(left.sim, action[0:6])
    assert_wire_targets(right.sim, action[7:13])


def test_missed_deadline_holds_the_measured_position_and_never_runs_the_late_action(rig, make_loop):
    fresh(rig)
    release = threading.Event()
    stale_action = [1.5, 2.0, -2.0, 1.0, 1.0, 1.0, 0.07]
    good_action = [0.05, 0.55, -0.45, 0.0, 0.3, 0.0, 0.02]
    calls = []

    def decide(obs, _deadline_s):
        calls.append(obs.step_index)
        if len(calls) == 1:
            release.wait(WAIT_S)  # slower than any deadline
            return act(obs, stale_action)
        return act(obs, good_action)

    loop = make_loop([rig.arm], decide)
    report = loop.tick()
    assert report.hold_reason is HoldReason.DEADLINE_MISSED
    assert_holds_measured(report, rig)
    # While the late call is still running, no second call is stacked behind it: hold again.
    busy = loop.tick()
    assert busy.hold_reason is HoldReason.DECIDER_BUSY
    assert_holds_measured(busy)
    release.set()
    deadline = time.monotonic() + WAIT_S
    # Tick at the loop's own rate, as run() does: an unpaced spin floods the virtual bus with
    # hold frames and starves the simulated arm's feedback thread on a loaded machine.
    while (r := loop.tick()).outcome is not Outcome.ACT:
        assert r.hold_reason is HoldReason.DECIDER_BUSY
        assert time.monotonic() < deadline
        time.sleep(1.0 / CONFIG.rate_hz)
    np.testing.assert_allclose(r.commands[0].joints_rad, good_action[:6], atol=1e-6)
    # The stale action never reached the wire.
    frames = rig.sim.received(p.JOINT_TARGET_IDS)
    firsts = [
        p.decode_joint_feedback(p.Frame(0x2A5, f.data)).angles_rad[0]
        for f in frames
        if f.arbitration_id == 0x155
    ]
    assert not any(abs(a - 1.5) < 1e-3 for a in firsts)
    assert loop.stats.holds[HoldReason.DEADLINE_MISSED] == 1


@pytest.mark.parametrize(
    ("decide", "reason"),
    [
        (
            lambda obs, _d: (_ for _ in ()).throw(ConnectionError("safeguard unreachable")),
            HoldReason.DECIDER_ERROR,
        ),
        (lambda obs, _d: None, HoldReason.NO_DECISION),
        (lambda obs, _d: act(obs, [0.0] * 7, step=obs.step_index - 1), HoldReason.STALE_DECISION),
        (lambda obs, _d: act(obs, [0.0] * 7, epoch=EPOCH + 1), HoldReason.STALE_DECISION),
        (lambda obs, _d: act(obs, [0.0] * 6), HoldReason.INVALID_DECISION),
        (lambda obs, _d: act(obs, [np.nan] + [0.0] * 6), HoldReason.INVALID_DECISION),
        (
            lambda obs, _d: Decision(DecisionKind.HOLD, obs.step_index, EPOCH, reason="verification failed"),
            HoldReason.SAFEGUARD_HOLD,
        ),
    ],
    ids=["lost-connection", "none", "old-step", "other-epoch", "wrong-size", "nan", "server-hold"],
)
def test_no_usable_decision_means_hold(rig, make_loop, decide, reason):
    fresh(rig)
    report = make_loop([rig.arm], decide).tick()
    assert report.hold_reason is reason, report.detail
    assert_holds_measured(report, rig)


def test_lost_feedback_holds_the_last_known_position_without_asking_for_a_decision(rig, make_loop):
    fresh(rig)
    calls = []
    offset = [0.0]  # the loop's clock, advanced instead of waiting for feedback to age

    def decide(obs, _d):
        calls.append(obs)
        return act(obs, [0.2, 0.7, -0.6, 0.0, 0.3, 0.0, 0.02])

    loop = make_loop([rig.arm], decide, clock=lambda: time.monotonic() + offset[0])
    assert loop.tick().outcome is Outcome.ACT
    rig.sim.pause_feedback()
    offset[0] = 1.0
    report = loop.tick()
    assert report.hold_reason is HoldReason.FEEDBACK_LOST
    assert "left" in report.detail
    assert_holds_measured(report)
    assert len(calls) == 1  # no observation from a stale state reaches the policy
    assert loop.next_step_index == 1


def respawn(obs, rows, *, epoch=EPOCH):
    return Decision(
        DecisionKind.RESPAWN,
        obs.step_index,
        epoch,
        trajectory=np.asarray(rows, dtype=np.float32),
        reason="TIDE above threshold",
    )


def _rows(start, n, step=0.01):
    return [[start[0] + step * (k + 1), *start[1:]] for k in range(n)]


def test_respawn_runs_one_row_per_tick_ignoring_act_until_done(rig, make_loop):
    fresh(rig)
    home = [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02]
    rows = _rows(home, 3)
    plan = iter([respawn, act, act, act])
    after = [0.0, 0.52, -0.5, 0.0, 0.3, 0.0, 0.02]

    def decide(obs, _d):
        kind = next(plan)
        return respawn(obs, rows) if kind is respawn else act(obs, after)

    loop = make_loop(
        [rig.arm],
        decide,
        config=ControlConfig(rate_hz=10, decision_deadline_ms=90, respawn_tolerance_rad=0.5),
    )
    reports = [loop.tick() for _ in range(4)]
    assert [r.outcome for r in reports] == [Outcome.RESPAWN] * 3 + [Outcome.ACT]
    for r, row in zip(reports, rows, strict=False):
        np.testing.assert_allclose(r.commands[0].joints_rad, row[:6], atol=1e-6)
    np.testing.assert_allclose(reports[3].commands[0].joints_rad, after[:6], atol=1e-6)
    assert loop.stats.respawn_rows == 3


@pytest.mark.parametrize("interruption", ["hold", "none", "deadline"])
def test_respawn_is_aborted_by_any_hold_and_never_resumed(rig, make_loop, interruption):
    fresh(rig)
    home = [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02]
    rows = _rows(home, 5)
    release = threading.Event()
    calls = []

    def decide(obs, _d):
        calls.append(obs.step_index)
        if len(calls) == 1:
            return respawn(obs, rows)
        if len(calls) == 2:
            if interruption == "hold":
                return Decision(DecisionKind.HOLD, obs.step_index, EPOCH)
            if interruption == "deadline":
                release.wait(WAIT_S)
            return None
        return act(obs, home)

    loop = make_loop([rig.arm], decide)
    assert loop.tick().outcome is Outcome.RESPAWN
    held = loop.tick()
    assert held.outcome is Outcome.HOLD
    assert "aborted" in held.detail
    assert_holds_measured(held)
    assert not loop.executing_respawn
    release.set()
    deadline = time.monotonic() + WAIT_S
    while (r := loop.tick()).outcome is not Outcome.ACT:
        assert r.outcome is Outcome.HOLD
        assert time.monotonic() < deadline
        time.sleep(1.0 / CONFIG.rate_hz)
    np.testing.assert_allclose(r.commands[0].joints_rad, home[:6], atol=1e-6)


def test_respawn_far_from_the_measured_pose_is_refused(rig, make_loop):
    fresh(rig)
    far = [[1.5, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02]]
    report = make_loop([rig.arm], lambda obs, _d: respawn(obs, far)).tick()
    assert report.hold_reason is HoldReason.RESPAWN_REJECTED
    assert_holds_measured(report, rig)


def test_emergency_stop_sends_0x150_on_every_arm_and_latches(two_rigs, make_loop):
    left, right = two_rigs
    fresh(left)
    fresh(right)
    loop = make_loop([left.arm, right.arm], lambda obs, _d: act(obs, [0.0, 0.5, -0.5, 0, 0.3, 0, 0.02] * 2))
    assert loop.tick().outcome is Outcome.ACT
    loop.emergency_stop("test")
    for r in two_rigs:
        assert r.sim.wait_until(lambda s: s.estopped, WAIT_S)
        assert r.sim.received([p.ID_EMERGENCY_STOP])[-1].data[0] == p.ESTOP_STOP
    n_before = len(left.sim.received())
    assert loop.tick().outcome is Outcome.EMERGENCY_STOP
    assert loop.run(max_ticks=3).ticks == 2  # run() returns at once: the stop is latched
    # Nothing is sent after the e-stop: no motion, no hold, and certainly no disable.
    assert left.sim.wait_until(lambda s: len(s.received()) >= n_before, WAIT_S)
    after = left.sim.received()[n_before:]
    assert not [f for f in after if f.arbitration_id != p.ID_EMERGENCY_STOP]


def test_run_ticks_at_the_configured_rate_and_holds_when_stopped(rig, make_loop):
    fresh(rig)
    stamps = []
    config = ControlConfig()  # 30 Hz, 25 ms deadline

    def decide(obs, _d):
        stamps.append(time.monotonic())
        return act(obs, [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02])

    loop = make_loop([rig.arm], decide, config=config)
    stats = loop.run(max_ticks=12)
    assert stats.ticks == 12
    assert stats.acts + sum(stats.holds.values()) == 12
    # A tick that holds on stale feedback (a busy host) asks for no decision, so the stamps are
    # of some ticks, not all: the first and the last are at least (n - 1) periods apart.
    assert len(stamps) >= 2
    elapsed = stamps[-1] - stamps[0]
    # Monotonic deadlines: periods of 33.3 ms, never faster; generous upper bound for a busy CI host.
    assert elapsed >= (len(stamps) - 1) * config.period_s - 0.005
    assert elapsed < 11 * config.period_s * 3


def test_a_disabled_motor_or_arm_error_holds_without_asking_for_a_decision(rig, make_loop):
    fresh(rig)
    calls = []
    loop = make_loop(
        [rig.arm], lambda obs, _d: calls.append(obs) or act(obs, [0.0, 0.5, -0.5, 0, 0.3, 0, 0.02])
    )
    assert loop.tick().outcome is Outcome.ACT
    with rig.sim._lock:
        rig.sim.motors_enabled[3] = False  # e.g. a driver fault, or the hardware e-stop button
    assert rig.bus.wait_for(lambda s: not s.motors_enabled[3], WAIT_S) is not None
    report = loop.tick()
    assert report.hold_reason is HoldReason.ARM_FAULT
    assert "motor(s) [4]" in report.detail
    assert len(calls) == 1
    # The client does not re-enable on its own.
    n = len(rig.sim.received([p.ID_MOTOR_ENABLE]))
    loop.tick()
    assert len(rig.sim.received([p.ID_MOTOR_ENABLE])) == n
