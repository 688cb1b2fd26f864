"""Slot timestamps: manual files, the recorded-signal heuristic, VLM request and answer handling."""

import base64
import json

import numpy as np
import pytest

from rewind.data.episode import Episode
from rewind.keyframes import (
    SlotAnnotations,
    VlmKeyframeClient,
    build_request,
    encode_png,
    gripper_events,
    heuristic_annotations,
    heuristic_slots,
    load_annotations,
    parse_answer,
    phase_transitions,
    recovery_annotations,
    recovery_slots,
    sample_frames,
)


def test_manual_round_trip_and_validation(tmp_path) -> None:
    ann = SlotAnnotations(("grasp", "lift"), {0: (41, 97), 3: (38, 102)})
    ann.save(tmp_path / "k.json")
    back = load_annotations(tmp_path / "k.json")
    assert back == ann
    assert back.frames[3] == (38, 102)
    with pytest.raises(ValueError, match="non-decreasing"):
        SlotAnnotations(("a", "b"), {0: (5, 2)})
    with pytest.raises(ValueError, match="2 slots"):
        SlotAnnotations(("a", "b"), {0: (5,)})
    (tmp_path / "bad.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match=r"not a rewind\.keyframes"):
        load_annotations(tmp_path / "bad.json")


def test_gripper_events_with_hysteresis() -> None:
    g = np.concatenate([np.full(20, 0.07), np.full(30, 0.0), np.full(25, 0.07)])
    g = g + np.random.default_rng(0).normal(scale=0.002, size=g.size)  # noise does not add events
    assert gripper_events(g, settle_frames=3) == [(23, "close"), (53, "open")]
    assert gripper_events(np.full(10, 0.03)) == []


def test_phase_transitions_skip_unknown() -> None:
    assert phase_transitions([-1, 0, 0, 1, -1, 1, 2, 2]) == [3, 6]


def _episode(index: int, phases: np.ndarray | None, gripper: np.ndarray) -> Episode:
    t = gripper.size
    actions = np.zeros((t, 7), np.float32)
    actions[:, 6] = gripper
    return Episode(index, "pick", 30.0, np.zeros((t, 21), np.float32), actions, phases=phases)


def test_heuristic_prefers_phases_then_gripper() -> None:
    g = np.concatenate([np.full(20, 0.07), np.full(30, 0.0), np.full(25, 0.07)]).astype(np.float32)
    phases = np.repeat([0, 1, 2], 25).astype(np.int64)
    assert heuristic_slots(_episode(0, phases, g), 2, settle_frames=2) == (27, 52)
    assert heuristic_slots(_episode(1, None, g), 2, settle_frames=2) == (22, 52)
    assert heuristic_slots(_episode(2, None, g), 3) is None
    ann, missing = heuristic_annotations(
        [_episode(0, phases, g), _episode(5, None, np.zeros(75, np.float32))], ["a", "b"]
    )
    assert ann.source == "heuristic"
    assert set(ann.frames) == {0}
    assert missing == (5,)


def test_recovery_slots_put_a_gripper_open_checkpoint_before_every_grasp() -> None:
    g = np.concatenate([np.full(40, 0.07), np.full(30, 0.0), np.full(25, 0.07)]).astype(np.float32)
    names, frames = recovery_slots(_episode(0, None, g), (6,), lead_frames=15, settle_frames=2)
    assert names == ("pre_grasp_1", "grasped_1", "released_1")
    assert frames == (25, 42, 72)  # the close crossing at 40: 15 frames before it, 2 after it
    assert g[frames[0]] == np.float32(0.07)  # the pre-grasp checkpoint has the gripper open
    # two grippers: names carry the gripper; an episode with another event sequence is left out
    two = np.zeros((95, 14), np.float32)
    two[:, 6] = g
    two[:, 13] = 0.07
    ep2 = Episode(1, "pick", 30.0, np.zeros((95, 21), np.float32), two)
    assert recovery_slots(ep2, (6, 13))[0] == ("g0_pre_grasp_1", "g0_grasped_1", "g0_released_1")
    ann, missing = recovery_annotations(
        [_episode(0, None, g), _episode(3, None, g), _episode(4, None, g[:50])]
    )
    assert ann.slot_names == ("pre_grasp_1", "grasped_1", "released_1")
    assert set(ann.frames) == {0, 3}
    assert missing == (4,)
    with pytest.raises(ValueError, match="no gripper events"):
        recovery_annotations([_episode(0, None, np.zeros(50, np.float32))])


def test_vlm_request_contains_prompt_and_frames() -> None:
    img = np.zeros((4, 5, 3), np.uint8)
    img[1, 2] = (255, 0, 0)
    b64 = encode_png(img)
    assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    body = build_request("m-1", [b64, b64], [0, 30], 2, task="pick the cube", slot_hints=["grasp", "lift"])
    assert body["model"] == "m-1"
    content = body["messages"][0]["content"]
    assert "exactly 2 frames" in content[0]["text"]
    assert "pick the cube" in content[0]["text"]
    assert "grasp, lift" in content[0]["text"]
    assert content[1] == {"type": "text", "text": "frame 0:"}
    assert content[2]["image_url"]["url"] == f"data:image/png;base64,{b64}"
    assert len(content) == 5
    with pytest.raises(ValueError, match="n_slots"):
        build_request("m", [b64], [0], 2)


def test_vlm_answer_parsing() -> None:
    shown = [0, 10, 20, 30]
    assert parse_answer('```json\n{"timestamps": [10, 30]}\n```', 2, shown) == (10, 30)
    for bad, msg in [
        ("no json here", "no JSON"),
        ('{"timestamps": [10]}', "expected 2"),
        ('{"timestamps": [30, 10]}', "time order"),
        ('{"timestamps": [10, 15]}', "among the frames"),
        ('{"timestamps": ["10", "30"]}', "integer"),
        ('{"timestamps": [10, 30}', "valid JSON"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_answer(bad, 2, shown)


def test_sampling_and_client_validation() -> None:
    assert sample_frames(100, 5) == [0, 25, 50, 74, 99]
    assert sample_frames(3, 10) == [0, 1, 2]
    with pytest.raises(ValueError, match="http"):
        VlmKeyframeClient("ftp://x", "m")
    assert "secret" not in repr(VlmKeyframeClient("https://x/v1/chat/completions", "m", api_key="secret"))
