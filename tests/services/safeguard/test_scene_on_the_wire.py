"""The scene on the wire (Evaluate/StreamEvaluate/EvaluateBatch ``scene(s)``), real gRPC on port 0
over the memory store and a real Redis: a session opened with ``scene_match_m`` decides exactly as
an in-process core fed the same scenes (the ladder skips a checkpoint whose scene moved); without
the option the scene is not read; a bad scene is INVALID_ARGUMENT and changes nothing."""

from __future__ import annotations

import grpc
import grpc.aio
import numpy as np
import pytest
from svc_helpers import cal_files, safeguard_stub, write_local, write_suite_artifacts

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import types_pb2
from rewind.conformal import Calibration
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.safeguard import SafeguardConfig, SafeguardSession
from rewind.tide import TideSettings
from services.common.artifacts import ArtifactKind
from services.common.tensors import encode_tensor

DIGEST = "5c" * 32
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
S0 = np.array([0.25, 0.15, 0.02, 0.40, -0.10, 0.0], np.float32)  # a cube and a fixture, metres
NUDGED = S0 + np.array([0.05, 0, 0, 0, 0, 0], np.float32)  # the cube slid 5 cm
# The ladder, its rungs matched to the scene within 3.5 cm; a 3-D arm whose index 2 is the gripper.
OVERRIDES = {
    "control_hz": HZ, "peak_gap_s": 0.1, "gripper_dims": "2", "max_joint_speed_rad_s": 5.0,
    "max_gripper_speed_m_s": 1.0, "respawn_target": "ladder", "gripper_open_min_m": 0.04,
    "scene_match_m": 0.035,
}  # fmt: skip


def _artifacts(root):  # type: ignore[no-untyped-def]
    # The progress clock alone alarms (the change bound at 5 never fires).
    return write_suite_artifacts(root, DIGEST, progress_s=0.5, change=5.0, hz=HZ)


def _steps(later: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Slot a peaks with the gripper open seeing S0, slot b with it closed; then a stall seeing
    ``later`` until the progress clock alarms: (chunk, feature, proprio, scene) per step."""

    def step(x: float, g: float, f: np.ndarray, scene: np.ndarray):  # type: ignore[no-untyped-def]
        p = np.array([x, x, g], np.float32)
        return np.tile(p, (4, 1)), f, p, scene

    return [step(0.1, 0.05, FA, S0), step(0.3, 0.0, FB, S0)] + [step(0.3, 0.0, FB, later)] * 30


def _request(sid: str, t: int, step, scene: bool = True) -> sg_pb2.EvaluateRequest:  # type: ignore[no-untyped-def]
    c, f, p, s = step
    req = sg_pb2.EvaluateRequest(
        session_id=sid,
        step_index=t,
        chunk=encode_tensor(c),
        feature=encode_tensor(f),
        proprio=encode_tensor(p),
    )
    if scene:
        req.scene.CopyFrom(encode_tensor(s))
    return req


def _overrides(**changes: object) -> list[sg_pb2.ConfigOverride]:
    out = []
    for k, v in {**OVERRIDES, **changes}.items():
        o = sg_pb2.ConfigOverride(key=k)
        if isinstance(v, str):
            o.string_value = v
        else:
            o.number_value = float(v)  # type: ignore[arg-type]
        out.append(o)
    return out


async def _open(stub, **changes: object) -> str:  # type: ignore[no-untyped-def]
    req = sg_pb2.OpenSessionRequest(
        robot_id="arm", checkpoint_db="db", calibration="cal", mode=sg_pb2.SESSION_MODE_GUARD,
        config_overrides=_overrides(**changes),
    )  # fmt: skip
    return str((await stub.OpenSession(req)).session_id)


def _reference(cal, db, steps, *, scene: bool, **changes: object):  # type: ignore[no-untyped-def]
    core = SafeguardSession(SafeguardConfig().with_overrides({**OVERRIDES, **changes}), cal, db)  # type: ignore[arg-type]
    return [core.step(c, f, p, s if scene else None) for c, f, p, s in steps]


def _first_respawn(decisions) -> tuple[int, str, str]:  # type: ignore[no-untyped-def]
    for t, d in enumerate(decisions):
        if d.kind == types_pb2.DECISION_KIND_RESPAWN:
            return t, d.respawn.slot_name, d.reason
    raise AssertionError("no respawn")


@pytest.mark.parametrize("store", ["memory", "redis"])
async def test_the_ladder_skips_a_checkpoint_whose_scene_moved_as_the_core_does(tmp_path, store, request):
    url = "memory://" if store == "memory" else request.getfixturevalue("redis_server").url
    cal, db = _artifacts(tmp_path)
    steps = _steps(NUDGED)
    ref = _reference(cal, db, steps, scene=True)
    ref_t, ref_slot, _ = next((t, d.respawn.slot_name, d.reason) for t, d in enumerate(ref) if d.respawn)
    assert ref_slot == "start"  # the cube moved since slot a peaked: a is skipped
    async with safeguard_stub(tmp_path, url) as stub:
        sid = await _open(stub)
        # the first half unary, the rest over a stream: one session, the same scenes
        unary = [(await stub.Evaluate(_request(sid, t, s))).decision for t, s in enumerate(steps[:10])]

        async def rest():  # type: ignore[no-untyped-def]
            for t in range(10, len(steps)):
                yield sg_pb2.StreamEvaluateRequest.FromString(_request(sid, t, steps[t]).SerializeToString())

        streamed = [r.decision async for r in stub.StreamEvaluate(rest())]
        got = unary + streamed
        assert [d.kind for d in got] == [int(d.kind) for d in ref]
        t, slot, reason = _first_respawn(got)
        assert (t, slot) == (ref_t, "start")
        assert "'a' (5 cm): skipped" in reason
        # Without scenes the same session layout respawns to a (nothing to compare).
        plain = await _open(stub)
        got = [
            (await stub.Evaluate(_request(plain, t, s, scene=False))).decision for t, s in enumerate(steps)
        ]
        assert _first_respawn(got)[1] == "a" == _first_respawn_core(cal, db, steps)


def _first_respawn_core(cal, db, steps) -> str:  # type: ignore[no-untyped-def]
    return next(d.respawn.slot_name for d in _reference(cal, db, steps, scene=False) if d.respawn)


async def test_without_scene_match_the_scene_is_not_read(tmp_path):
    _cal, _db = _artifacts(tmp_path)
    steps = _steps(NUDGED)
    async with safeguard_stub(tmp_path) as stub:
        sid = await _open(stub, scene_match_m="none")
        got = [(await stub.Evaluate(_request(sid, t, s))).decision for t, s in enumerate(steps)]
        assert _first_respawn(got)[1] == "a"
        # not read at all: a scene of any size passes
        odd = _request(sid, len(steps), steps[-1])
        odd.scene.CopyFrom(encode_tensor(np.zeros(4, np.float32)))
        await stub.Evaluate(odd)


async def test_a_bad_scene_is_invalid_argument_and_changes_nothing(tmp_path):
    _artifacts(tmp_path)
    steps = _steps(NUDGED)
    async with safeguard_stub(tmp_path) as stub:
        sid = await _open(stub)
        await stub.Evaluate(_request(sid, 0, steps[0]))
        for bad in (np.zeros(4, np.float32), np.zeros(9, np.float32), np.array([np.nan] * 6, np.float32)):
            req = _request(sid, 1, steps[1])
            req.scene.CopyFrom(encode_tensor(bad))
            with pytest.raises(grpc.aio.AioRpcError) as err:
                await stub.Evaluate(req)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "scene" in (err.value.details() or "")
        summary = (await stub.GetSession(sg_pb2.GetSessionRequest(session_id=sid))).session.summary
        assert summary.steps == 1
        await stub.Evaluate(_request(sid, 1, steps[1]))  # the same step, with its scene, is taken


async def test_a_batch_carries_each_items_scene(tmp_path):
    cal, db = _artifacts(tmp_path)
    moved, still = _steps(NUDGED), _steps(S0)
    async with safeguard_stub(tmp_path) as stub:
        sids = [await _open(stub), await _open(stub)]
        answers = []
        for t in range(len(moved)):
            items = (moved[t], still[t])
            req = sg_pb2.EvaluateBatchRequest(
                session_ids=sids,
                step_indices=[t, t],
                chunks=encode_tensor(np.stack([i[0] for i in items])),
                features=encode_tensor(np.stack([i[1] for i in items])),
                proprios=encode_tensor(np.stack([i[2] for i in items])),
                scenes=encode_tensor(np.stack([i[3] for i in items])),
            )
            resp = await stub.EvaluateBatch(req)
            assert not resp.errors
            answers.append(resp.decisions)
        assert _first_respawn([a[0] for a in answers])[1] == "start"  # robot 0's cube moved
        assert _first_respawn([a[1] for a in answers])[1] == "a"  # robot 1's did not
        for r, steps in enumerate((moved, still)):
            ref = _reference(cal, db, steps, scene=True)
            assert [a[r].kind for a in answers] == [int(d.kind) for d in ref]


async def test_open_session_says_which_frame_the_scene_detector_reads(tmp_path):  # type: ignore[no-untyped-def]
    """A calibration with the scene detector tells the client its frame at OpenSession (so a client
    with object state sends scenes); the scene then moves the session's scene score and alarms."""
    cal, _ = _artifacts(tmp_path)
    dets = DetectorSet(
        (*cal.detectors.entries, DetectorThreshold(Detector.SCENE, 0.03, 0.02, 40, 0.02)),  # type: ignore[union-attr]
        0.06, control_hz=HZ, gate_steps=3, scene_frame="objects",
    )  # fmt: skip
    scene_cal = Calibration(
        "episode_max", 0.05, 40, 0.5, 0, TideSettings(np.ones(3, np.float32)), 4, DIGEST, detectors=dets
    )
    write_local(tmp_path, ArtifactKind.CALIBRATION, "scene_cal", cal_files(scene_cal))
    async with safeguard_stub(tmp_path) as stub:
        plain = await stub.OpenSession(
            sg_pb2.OpenSessionRequest(robot_id="arm", checkpoint_db="db", calibration="cal",
                                      mode=sg_pb2.SESSION_MODE_MONITOR, config_overrides=_overrides(scene_match_m="none"))
        )  # fmt: skip
        assert plain.scene_frame == ""
        opened = await stub.OpenSession(
            sg_pb2.OpenSessionRequest(robot_id="arm", checkpoint_db="db", calibration="scene_cal",
                                      mode=sg_pb2.SESSION_MODE_GUARD, config_overrides=_overrides(scene_match_m="none"))
        )  # fmt: skip
        assert opened.scene_frame == "objects"
        steps = _steps(NUDGED)
        first = (await stub.Evaluate(_request(opened.session_id, 0, steps[0]))).decision
        second = (await stub.Evaluate(_request(opened.session_id, 1, steps[1]))).decision
        assert np.isnan(first.scene_score)
        assert second.scene_score == 0.0  # the same scene: nothing moved
        req = _request(opened.session_id, 2, steps[2])  # the cube slid 5 cm, the fixture moved 10 cm
        req.scene.CopyFrom(encode_tensor(NUDGED + np.array([0, 0, 0, 0.10, 0, 0], np.float32)))
        d = (await stub.Evaluate(req)).decision
        assert d.scene_score == pytest.approx(0.10, rel=1e-5)  # the largest move of a point
        assert d.detector == "scene"
        assert d.kind == types_pb2.DECISION_KIND_RESPAWN
