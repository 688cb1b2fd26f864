"""The Piper model: DH kinematics, joint limits, gripper stroke, gravity compensation, efforts."""

import math

import mujoco
import numpy as np
import pytest

from rewind.sim import make_env
from rewind.sim.piper import (
    GRIPPER_MAX_OPENING,
    JOINT_LOWER,
    JOINT_UPPER,
    forward_kinematics,
)


def test_vendor_dh_puts_the_zero_pose_flange_where_the_sdk_says():
    t = forward_kinematics(np.zeros(6))
    np.testing.assert_allclose(t[:3, 3], [0.0561, 0.0, 0.2133], atol=5e-4)
    pitch = math.degrees(math.asin(-t[2, 0]))
    assert pitch == pytest.approx(85.0, abs=0.1)


def test_mjcf_link_frames_follow_the_dh_chain_for_random_angles():
    env = make_env("pick_place")
    m, d = env.model, env.data
    arm = env.task.arm_handles[0]
    base = m.body("base").id
    flange = m.body("link6").id
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(JOINT_LOWER, JOINT_UPPER)
        d.qpos[arm.qadr] = q
        mujoco.mj_kinematics(m, d)
        base_pose = np.eye(4)
        base_pose[:3, :3] = d.xmat[base].reshape(3, 3)
        base_pose[:3, 3] = d.xpos[base]
        expected = base_pose @ forward_kinematics(q)
        np.testing.assert_allclose(d.xpos[flange], expected[:3, 3], atol=1e-6)
        np.testing.assert_allclose(d.xmat[flange].reshape(3, 3), expected[:3, :3], atol=1e-6)


def test_joint_limits_and_gripper_stroke_are_the_real_arms():
    spec = make_env("pick_place").spec
    np.testing.assert_allclose(spec.action_low, [-2.618, 0.0, -2.967, -1.745, -1.22, -2.094, 0.0], atol=1e-6)
    np.testing.assert_allclose(spec.action_high, [2.618, 3.14, 0.0, 1.745, 1.22, 2.094, 0.07], atol=1e-6)


def test_arm_holds_its_pose_against_gravity_and_reports_holding_torques():
    env = make_env("pick_place")
    obs = env.reset(0)
    hold = obs.state[:7].copy()
    for _ in range(60):
        obs, *_ = env.step(hold)
    np.testing.assert_allclose(obs.state[:6], hold[:6], atol=2e-3)
    assert np.all(np.abs(obs.state[7:13]) < 1e-2)  # at rest
    # Shoulder and elbow carry the arm's weight: the motors must report it.
    assert abs(obs.state[15]) > 0.5
    assert abs(obs.state[16]) > 0.2


def test_gripper_tracks_the_opening_target_in_metres():
    env = make_env("pick_place")
    obs = env.reset(0)
    for target in (0.02, GRIPPER_MAX_OPENING, 0.0):
        action = obs.state[:7].copy()
        action[6] = target
        for _ in range(20):
            obs, *_ = env.step(action)
        assert obs.state[6] == pytest.approx(target, abs=2e-3)


def test_the_safeguards_kinematics_tool_point_is_the_sims_tcp_site_and_its_lift_goes_straight_up():
    from rewind.kinematics import lifted_joints, tool_pose

    env = make_env("pick_place")
    m, d = env.model, env.data
    arm = env.task.arm_handles[0]
    base = m.body("base").id
    site = arm.tcp
    env.reset(300000)
    q = np.array([0.2, 1.6, -1.3, 0.0, 0.9, 0.0])  # reaching down in front of the base
    for lift in (0.0, 0.06):
        x = q if lift == 0.0 else lifted_joints(q, lift)
        assert x is not None
        d.qpos[arm.qadr] = x
        mujoco.mj_kinematics(m, d)
        base_pose = np.eye(4)
        base_pose[:3, :3] = d.xmat[base].reshape(3, 3)
        base_pose[:3, 3] = d.xpos[base]
        np.testing.assert_allclose(d.site_xpos[site], (base_pose @ tool_pose(x))[:3, 3], atol=1e-6)
        if lift == 0.0:
            start = d.site_xpos[site].copy()
    np.testing.assert_allclose(d.site_xpos[site] - start, [0.0, 0.0, 0.06], atol=2e-3)
