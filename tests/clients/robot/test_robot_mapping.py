"""robot.yaml's observation mapping: parsing, the check against the policy's inputs, and the
state/camera transforms the loop applies each tick."""

import numpy as np
import pytest

from clients.robot.config import ConfigError, ControlConfig, config_from_mapping
from clients.robot.control import ControlLoop, Decision, DecisionKind, Outcome
from clients.robot.mapping import FrameTransform, MappingError, PolicyInputs, observation_layout

JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")


def names(quantities, prefix=""):
    return tuple(f"{prefix}{j}.{q}" for q in quantities for j in JOINTS)


def one_arm(**extra):
    return config_from_mapping({"robot_id": "r", "arms": [{"name": "left", "channel": "can0"}], **extra})


def two_arms(**extra):
    arms = [{"name": "left", "channel": "can0"}, {"name": "right", "channel": "can1"}]
    return config_from_mapping({"robot_id": "r", "arms": arms, **extra})


def policy(state, actions=None, *, positions=None, env=0, cameras=(), hz=30.0):
    actions = actions if actions is not None else names(["pos"])
    if positions is None:
        positions = tuple(state.index(a) if a in state else i for i, a in enumerate(actions))
    return PolicyInputs(
        policy_id="p", digest="d" * 64, state_names=tuple(state), action_names=tuple(actions),
        environment_state_size=env, cameras=tuple(cameras), position_indices=tuple(positions),
        chunk_size=8, feature_dim=16, control_hz=hz,
    )  # fmt: skip


def test_state_presets_per_arm_and_by_name():
    assert one_arm().state_names == names(["pos", "vel", "effort"])  # today's default: 21 per arm
    assert one_arm(observation={"state": "positions"}).state_names == names(["pos"])
    cfg = two_arms(observation={"state": {"left": "positions", "right": "positions_velocities_efforts"}})
    assert cfg.state_names == names(["pos"], "left_") + names(["pos", "vel", "effort"], "right_")
    listed = ["gripper.pos", "joint1.pos", "joint1.effort"]
    assert one_arm(observation={"state": listed}).state_names == tuple(listed)


@pytest.mark.parametrize(
    ("observation", "message"),
    [
        ({"state": "joints"}, "not one of positions, positions_velocities_efforts"),
        ({"state": {"left": "positions"}}, "missing \\['right'\\]"),
        ({"state": ["left_joint1.pos", "left_joint9.pos"]}, "left_joint9.pos"),
        ({"state": ["left_joint1.pos", "left_joint1.pos"]}, "twice"),
        ({"state": "positions", "environment_state": True}, "unknown key"),
    ],
)
def test_bad_observation_sections_are_refused(observation, message):
    with pytest.raises(ConfigError, match=message):
        two_arms(observation=observation)


def test_camera_crop_and_resize_are_validated():
    cam = {"name": "top", "width": 640, "height": 480, "crop": [0, 80, 480, 480], "resize": [96, 96]}
    cfg = one_arm(cameras=[cam])
    assert cfg.cameras[0].output_size == (96, 96)
    for bad, message in (
        ({"crop": [0, 200, 480, 480]}, "does not fit"),
        ({"crop": [0, 0, 10]}, "crop must be"),
        ({"resize": [96, 0]}, "positive"),
        ({"resize": "96x96"}, "resize must be"),
    ):
        with pytest.raises(ConfigError, match=message):
            one_arm(cameras=[{"name": "top", **bad}])


def test_a_policy_on_seven_values_per_arm_is_refused_with_every_reason():
    # The robot's default sends 42 values; this policy reads 14 and a camera and environment state.
    p = policy(names(["pos"], "left_") + names(["pos"], "right_"), names(["pos"], "left_") + names(["pos"], "right_"),
               env=9, cameras=[("top", 96, 128)], hz=50.0)  # fmt: skip
    with pytest.raises(MappingError) as err:
        observation_layout(two_arms(), p)
    msg = str(err.value)
    assert "\n" not in msg
    for part in (
        "reads 14 state values",
        "robot.yaml maps 42 (left: positions_velocities_efforts (21), right: positions_velocities_efforts (21))",
        "environment_state (9 values",
        "camera 'top'",
        "50 Hz",
    ):
        assert part in msg, msg


def test_state_names_in_the_robots_terms_must_agree_in_order():
    swapped = names(["pos"], "right_") + names(["pos"], "left_")
    with pytest.raises(MappingError, match=r"state value 0 is 'right_joint1\.pos' for the policy"):
        observation_layout(two_arms(observation={"state": "positions"}), policy(swapped, swapped))


def test_position_indices_must_select_the_joint_positions():
    # A policy on foreign names (s0..s13): only widths are comparable, but the safeguard plans
    # from state[position_indices], which must be where robot.yaml puts the arm's positions.
    state = tuple(f"s{i}" for i in range(14))
    cfg = one_arm(observation={"state": list(names(["vel"]) + names(["pos"]))})
    with pytest.raises(
        MappingError, match=r"\(state\[position_indices\]\) would be \[joint1.vel for joint1.pos"
    ):
        observation_layout(cfg, policy(state, names(["pos"]), positions=range(7)))
    layout = observation_layout(cfg, policy(state, names(["pos"]), positions=range(7, 14)))
    np.testing.assert_array_equal(layout.state_index, [*range(7, 14), *range(7)])


def test_cameras_are_matched_by_name_and_size():
    cams = [{"name": "top", "width": 640, "height": 480, "resize": [96, 128]}, {"name": "wrist"}]
    p = policy(names(["pos"]), cameras=[("top", 96, 128)])
    with pytest.raises(MappingError, match=r"camera\(s\) \['wrist'\] are not inputs of the policy"):
        observation_layout(one_arm(observation={"state": "positions"}, cameras=cams), p)
    with pytest.raises(MappingError, match="camera 'top' gives 480x640 frames, the policy reads 96x128"):
        observation_layout(one_arm(observation={"state": "positions"}, cameras=[{"name": "top"}]), p)
    layout = observation_layout(one_arm(observation={"state": "positions"}, cameras=cams[:1]), p)
    assert set(layout.cameras) == {"top"}


def test_frame_transform_crops_then_resizes_bilinearly():
    cfg = one_arm(cameras=[{"name": "c", "width": 8, "height": 4, "crop": [0, 2, 4, 4], "resize": [2, 2]}])
    t = FrameTransform(cfg.cameras[0])
    frame = np.zeros((4, 8, 3), np.uint8)
    frame[:, 2:6] = np.arange(4, dtype=np.uint8)[None, :, None] * 40  # columns 0, 40, 80, 120 in the crop
    frame[:, :2] = frame[:, 6:] = 255  # outside the crop: must not leak in
    out = t(frame)
    assert out.shape == (2, 2, 3)
    # Halving by two with half-pixel centres averages neighbouring pairs: (0+40)/2, (80+120)/2.
    np.testing.assert_array_equal(out[:, :, 0], [[20, 100], [20, 100]])
    assert t(np.zeros((3, 8, 3), np.uint8)) is None  # too small for the crop: no frame, not garbage
    same = FrameTransform(one_arm(cameras=[{"name": "c", "width": 8, "height": 4}]).cameras[0])
    np.testing.assert_array_equal(same(frame), frame)


class StillCamera:
    name = "top"

    def __init__(self, h, w):
        self.frame = np.full((h, w, 3), 7, np.uint8)

    def latest(self):
        return self.frame


def test_the_loop_sends_the_mapped_state_and_transformed_frames(rig):
    cams = [{"name": "top", "width": 64, "height": 48, "resize": [24, 32]}]
    cfg = one_arm(observation={"state": "positions"}, cameras=cams)
    layout = observation_layout(cfg, policy(names(["pos"]), cameras=[("top", 24, 32)]))
    seen = []

    def decide(observation, deadline_s):
        seen.append(observation)
        return Decision(DecisionKind.HOLD, observation.step_index, 1)

    rig.arm.enable(5.0)
    assert rig.bus.wait_for(lambda s: s.motor_stamp_s is not None, 5.0) is not None
    loop = ControlLoop(
        [rig.arm], decide, session_epoch=1, layout=layout, cameras=[StillCamera(48, 64)],
        config=ControlConfig(rate_hz=10, decision_deadline_ms=90, feedback_timeout_ms=500),
    )  # fmt: skip
    try:
        report = loop.tick()
    finally:
        loop.close()
    assert report.outcome is Outcome.HOLD
    (obs,) = seen
    fb = report.feedback[0]
    np.testing.assert_allclose(obs.state, np.append(fb.positions_rad, fb.gripper_m), atol=1e-6)
    assert obs.images["top"].shape == (24, 32, 3)
    assert int(obs.images["top"].max()) == 7
