"""Property-based fuzzing of every RPC of both gRPC services (hypothesis), against one real
inference server and one real safeguard on a real Redis, in process, on port 0.

For every generated request: the answer is a decision or a precise status, never INTERNAL or
UNKNOWN; a refused request changes nothing (the session's record and store version are as
before); a healthy session stepped between the fuzzed requests keeps making exactly the
decisions of an undisturbed core; the servers keep answering. The quotas below add up to more
than 10,000 generated requests per run; requests are cheap and the servers are shared, so the
whole file stays within about a minute and a half on a loaded two-core machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_helpers import LoopThread
from svc_helpers import TINY_POLICY, episode, local_setup

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from rewind.policies import read_spec
from rewind.safeguard import SafeguardConfig, SafeguardSession
from services.common.convert import encode_observation
from services.common.tensors import decode_tensor, encode_tensor
from services.inference.server import create_server as create_inference
from services.inference.settings import InferenceSettings
from services.safeguard.server import create_server as create_safeguard
from services.safeguard.settings import SafeguardSettings

# A refused request gets one of these; INTERNAL and UNKNOWN never.
REFUSALS = {
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.ABORTED,
    grpc.StatusCode.FAILED_PRECONDITION,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.UNAVAILABLE,
}
RPCS = {
    "Evaluate", "StreamEvaluate", "EvaluateBatch", "Step", "StreamSteps", "OpenSession", "GetSession",
    "CloseSession", "GetPolicyInfo", "PredictChunk",
}  # fmt: skip


def fuzz(n: int) -> settings:
    return settings(
        max_examples=n, deadline=None, database=None, suppress_health_check=list(HealthCheck), print_blob=True
    )


@dataclass
class Stack:
    spec: object
    setup: object
    sg: sg_grpc.SafeguardServiceStub
    inf: inf_grpc.InferenceServiceStub
    episode: list
    reference: list
    healthy: str = ""
    healthy_t: int = 0
    fuzz_sid: str = ""
    fuzz_record: tuple[int, int, int] = (0, 0, 0)  # the fuzz session's record after the last request
    sent: dict[str, int] = field(default_factory=dict)

    def count(self, rpc: str, n: int = 1) -> None:
        self.sent[rpc] = self.sent.get(rpc, 0) + n

    def healthy_step(self) -> None:
        """One step of the healthy session: exactly the undisturbed core's decision."""
        if self.healthy_t == len(self.episode):
            self.sg.CloseSession(sg_pb2.CloseSessionRequest(session_id=self.healthy))
            self.healthy = open_ok(self.sg)
            self.healthy_t = 0
        t = self.healthy_t
        d = self.sg.Evaluate(evaluate_request(self.healthy, t, *self.episode[t])).decision
        ref = self.reference[t]
        assert d.kind == int(ref.kind), d.reason
        np.testing.assert_array_equal(decode_tensor(d.action), ref.action)
        assert d.step_index == t
        assert d.session_epoch == 1
        self.healthy_t += 1

    def record(self, sid: str) -> tuple[int, int, int]:
        info = self.sg.GetSession(sg_pb2.GetSessionRequest(session_id=sid)).session
        return info.summary.steps, info.session_epoch, info.updated_unix_ms

    def fuzz_after(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """(before, after) of the fuzz session around the request just made: only the fuzz
        requests touch it, so "before" is the record read after the previous one."""
        before, self.fuzz_record = self.fuzz_record, self.record(self.fuzz_sid)
        return before, self.fuzz_record


def open_ok(stub: sg_grpc.SafeguardServiceStub) -> str:
    req = sg_pb2.OpenSessionRequest(robot_id="arm", checkpoint_db="db", calibration="cal", mode=1)
    return stub.OpenSession(req).session_id


def evaluate_request(sid: str, t: int, chunk, feature, proprio) -> sg_pb2.EvaluateRequest:
    return sg_pb2.EvaluateRequest(
        session_id=sid,
        step_index=t,
        chunk=encode_tensor(chunk),
        feature=encode_tensor(feature),
        proprio=encode_tensor(proprio),
    )


@pytest.fixture(scope="module")
def stack(tmp_path_factory, redis_module):
    redis = redis_module
    tmp = tmp_path_factory.mktemp("fuzz")
    spec = read_spec(TINY_POLICY)
    setup = local_setup(
        tmp / "artifacts", spec.digest, chunk_size=spec.chunk_size, action_dim=spec.action_size,
        feature_dim=spec.feature_dim,
    )  # fmt: skip
    loop = LoopThread()

    async def start():
        inference = create_inference(
            InferenceSettings(port=0, policies=str(TINY_POLICY), max_wait_ms=0.0, torch_threads=1)
        )
        await inference.start()
        safeguard = create_safeguard(
            SafeguardSettings(
                port=0, artifacts_dir=setup.root, inference_target=inference.address, state_url=redis.url,
                max_message_bytes=256 * 1024,
            )
        )  # fmt: skip
        await safeguard.start()
        return inference, safeguard

    inference, safeguard = loop.run(start())
    sg_channel = grpc.insecure_channel(safeguard.address)
    inf_channel = grpc.insecure_channel(inference.address)
    steps = episode(setup, 60, jump_at=40)
    core = SafeguardSession(SafeguardConfig(control_hz=spec.control_hz), setup.calibration, setup.db)
    s = Stack(
        spec, setup, sg_grpc.SafeguardServiceStub(sg_channel), inf_grpc.InferenceServiceStub(inf_channel),
        steps, [core.step(*x) for x in steps],
    )  # fmt: skip
    s.healthy = open_ok(s.sg)
    s.fuzz_sid = open_ok(s.sg)
    s.fuzz_record = s.record(s.fuzz_sid)
    yield s
    sg_channel.close()
    inf_channel.close()

    async def stop():
        await safeguard.stop(0)
        await inference.stop(0)

    loop.run(stop())
    loop.close()
    total = sum(s.sent.values())
    print(f"\nfuzzed {total} generated requests: {dict(sorted(s.sent.items()))}")
    if set(s.sent) == RPCS:  # the whole module ran (not a -k selection)
        assert total >= 10_000, s.sent


def expect_ok_or_refusal(call) -> grpc.StatusCode:
    """Run ``call``; OK or a refusal from REFUSALS, never INTERNAL/UNKNOWN."""
    try:
        call()
    except grpc.RpcError as err:
        code, details = err.code(), err.details()
    else:
        return grpc.StatusCode.OK
    assert code in REFUSALS, f"{code}: {details}"
    return code


# --- strategies -------------------------------------------------------------------------------

_DIMS = st.sampled_from([0, 1, 2, 3, 5, 6, 16, 32, 40, 2**31, 2**62, -1])
_FLOATS = st.sampled_from([0.0, 1.0, -1.0, 1e308, -1e308, math.inf, -math.inf, math.nan, 1e-310, 3.4e38])


@st.composite
def tensors(draw, valid: np.ndarray | None = None):
    """A Tensor message: the valid one, a mutation of it, or anything."""
    how = draw(st.sampled_from(["valid", "dtype", "shape", "data", "values", "random"]))
    base = valid if valid is not None else np.zeros(3, np.float32)
    msg = encode_tensor(base)
    if how == "valid":
        return msg
    if how == "dtype":
        msg.dtype = draw(st.integers(0, 12))
    elif how == "shape":
        del msg.shape[:]
        msg.shape.extend(draw(st.lists(_DIMS, max_size=5)))
    elif how == "data":
        msg.data = draw(st.binary(max_size=512))
    elif how == "values":
        arr = base.astype(np.float32).copy()
        if arr.size:
            with np.errstate(over="ignore"):  # 1e308 becomes inf in float32: one more bad value
                arr.flat[draw(st.integers(0, arr.size - 1))] = draw(_FLOATS)
        msg = encode_tensor(arr)
    else:
        msg = types_pb2.Tensor(
            dtype=draw(st.integers(0, 12)),
            shape=draw(st.lists(_DIMS, max_size=4)),
            data=draw(st.binary(max_size=256)),
        )
    return msg


_IDS = st.one_of(
    st.just(""), st.text(max_size=40), st.sampled_from(["no-such-session", "0" * 32, "\x00", "é" * 300])
)
_STEPS = st.one_of(st.integers(-3, 200), st.sampled_from([-(2**63), 2**63 - 1, 2**31, 10**12]))


@st.composite
def evaluate_requests(draw, stack: Stack):
    c, f, p = stack.episode[draw(st.integers(0, len(stack.episode) - 1))]
    sid = draw(st.one_of(st.just(stack.fuzz_sid), _IDS))
    req = sg_pb2.EvaluateRequest(session_id=sid, step_index=draw(_STEPS))
    for name, valid in (("chunk", c), ("feature", f), ("proprio", p)):
        if draw(st.booleans()) or draw(st.integers(0, 9)) > 0:
            getattr(req, name).CopyFrom(draw(tensors(valid)))
    return req


@st.composite
def observations(draw, stack: Stack):
    spec = stack.spec
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    state = rng.normal(0, 0.2, spec.state_size).astype(np.float32)
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    obs = encode_observation(Observation(state=state, environment_state=None, images=images, step_index=0))
    obs.step_index = draw(_STEPS)
    # Valid observations run the policy (the expensive part): mostly mutated ones, which must be
    # refused before any forward pass.
    which = draw(st.sampled_from(["valid"] + ["state", "image", "images", "env", "nostate"] * 3))
    if which == "state":
        obs.state.CopyFrom(draw(tensors(state)))
    elif which == "image":
        img = obs.images[0]
        img.camera = draw(st.sampled_from([img.camera, "", "side", "top\x00"]))
        img.encoding = draw(st.integers(0, 5))
        img.height = draw(st.sampled_from([img.height, 0, 1, 2**31 - 1, 4096]))
        img.width = draw(st.sampled_from([img.width, 0, 1, 2**31 - 1]))
        img.data = draw(
            st.one_of(st.just(img.data), st.binary(max_size=300), st.just(b"\x89PNG\r\n\x1a\n" * 4))
        )
    elif which == "images":
        extra = draw(st.integers(0, 2))
        for _ in range(extra):
            obs.images.add().CopyFrom(obs.images[0])
        if not extra:
            del obs.images[:]
    elif which == "env":
        obs.environment_state.CopyFrom(draw(tensors(np.zeros(2, np.float32))))
    elif which == "nostate":
        obs.ClearField("state")
    return obs


_OVERRIDE_KEYS = st.sampled_from(
    ["peak_gap_s", "cooldown_s", "control_hz", "max_respawn_s", "preset", "gripper_dims", "n_execute",
     "execution", "no_peak_policy", "respawn_target", "verify_min_similarity", "max_respawns",
     "retry_jitter_rad", "alarm_from_step", "use_similarity_gates", "", "warp"]
)  # fmt: skip


@st.composite
def overrides(draw):
    o = sg_pb2.ConfigOverride(key=draw(_OVERRIDE_KEYS))
    which = draw(st.sampled_from(["number_value", "int_value", "bool_value", "string_value", "none"]))
    if which == "number_value":
        o.number_value = draw(st.one_of(_FLOATS, st.floats()))
    elif which == "int_value":
        o.int_value = draw(st.integers(-(2**63), 2**63 - 1))
    elif which == "bool_value":
        o.bool_value = draw(st.booleans())
    elif which == "string_value":
        o.string_value = draw(
            st.one_of(st.text(max_size=20), st.sampled_from(["paper", "1,2", "piper", "queue"]))
        )
    return o


_REFS = st.one_of(
    st.sampled_from(["db", "cal", "db@production", "cal@production", "db@", "@", "db@" + "0" * 64, "../cal"]),
    st.text(max_size=30),
)


@st.composite
def open_requests(draw):
    return sg_pb2.OpenSessionRequest(
        robot_id=draw(st.one_of(st.just("arm"), st.text(max_size=30))),
        policy_id=draw(st.one_of(st.just(""), st.just("tiny/act_cvae"), st.text(max_size=20))),
        checkpoint_db=draw(st.one_of(st.just("db"), _REFS)),
        calibration=draw(st.one_of(st.just("cal"), _REFS)),
        mode=draw(st.integers(0, 4)),
        config_overrides=draw(st.lists(overrides(), max_size=3)),
    )


# --- the properties ---------------------------------------------------------------------------


@fuzz(1700)
@given(data=st.data())
def test_fuzz_evaluate(stack, data):
    req = data.draw(evaluate_requests(stack))
    code = expect_ok_or_refusal(lambda: stack.sg.Evaluate(req))
    stack.count("Evaluate")
    if req.session_id != stack.fuzz_sid and stack.sent["Evaluate"] % 4:
        return  # names another session; every 4th such request still checks the fuzz session
    before, after = stack.fuzz_after()
    if code is not grpc.StatusCode.OK or req.session_id != stack.fuzz_sid:
        assert after == before, f"refused {code} but the session changed"
    else:
        assert after[0] == before[0] + 1
    if stack.sent["Evaluate"] % 8 == 0:
        stack.healthy_step()


@fuzz(450)
@given(data=st.data())
def test_fuzz_stream_evaluate(stack, data):
    reqs = data.draw(st.lists(evaluate_requests(stack), min_size=4, max_size=10))
    for r in reqs:
        r.session_id = stack.fuzz_sid
    answered = 0

    def call():
        nonlocal answered
        wire = (sg_pb2.StreamEvaluateRequest.FromString(r.SerializeToString()) for r in reqs)
        for _ in stack.sg.StreamEvaluate(wire):
            answered += 1

    expect_ok_or_refusal(call)
    stack.count("StreamEvaluate", len(reqs))
    before, after = stack.fuzz_after()
    assert after[0] == before[0] + answered  # each answered message one step; refused ones none
    stack.healthy_step()


@st.composite
def batch_requests(draw, stack: Stack):
    """An EvaluateBatchRequest of 0-4 items: ids of the fuzz session or anything, step indices
    of any kind, and each tensor the items' valid stack, a mutation of it, or anything."""
    n = draw(st.integers(0, 4))
    picks = [stack.episode[draw(st.integers(0, len(stack.episode) - 1))] for _ in range(n)]
    req = sg_pb2.EvaluateBatchRequest(
        session_ids=[draw(st.one_of(st.just(stack.fuzz_sid), _IDS)) for _ in range(n)],
        step_indices=[draw(_STEPS) for _ in range(n + draw(st.sampled_from([0, 0, 0, 1, -1])) if n else n)],
    )
    for name, j in (("chunks", 0), ("features", 1), ("proprios", 2)):
        valid = np.stack([p[j] for p in picks]) if n else np.zeros((0, 3), np.float32)
        if draw(st.booleans()) or draw(st.integers(0, 9)) > 0:
            getattr(req, name).CopyFrom(draw(tensors(valid)))
    return req


@fuzz(400)
@given(data=st.data())
def test_fuzz_evaluate_batch(stack, data):
    req = data.draw(batch_requests(stack))
    resp = None

    def call():
        nonlocal resp
        resp = stack.sg.EvaluateBatch(req)

    code = expect_ok_or_refusal(call)
    stack.count("EvaluateBatch")
    before, after = stack.fuzz_after()
    if code is not grpc.StatusCode.OK:
        assert after == before, f"refused {code} but the session changed"
    else:
        assert resp is not None
        assert len(resp.decisions) == len(req.session_ids)
        failed = {e.index for e in resp.errors}
        for e in resp.errors:  # each failed item: a refusal, never INTERNAL/UNKNOWN
            assert e.code in {c.value[0] for c in REFUSALS}, (e.code, e.message)
        answered = [i for i, sid in enumerate(req.session_ids) if sid == stack.fuzz_sid and i not in failed]
        assert len(answered) <= 1  # a session appears once per batch
        assert after[0] == before[0] + len(answered)
        for i in answered:
            assert resp.decisions[i].step_index == req.step_indices[i]
    stack.healthy_step()


@fuzz(1100)
@given(data=st.data())
def test_fuzz_step(stack, data):
    obs = data.draw(observations(stack))
    sid = data.draw(st.one_of(st.just(stack.fuzz_sid), _IDS))
    deadline = data.draw(st.sampled_from([0, 1, 33, 500, 2000, 2001, 2**32 - 1]))
    req = sg_pb2.StepRequest(session_id=sid, observation=obs, deadline_ms=deadline)
    code = expect_ok_or_refusal(lambda: stack.sg.Step(req))
    stack.count("Step")
    if sid != stack.fuzz_sid and stack.sent["Step"] % 4:
        return  # as in test_fuzz_evaluate
    before, after = stack.fuzz_after()
    if code is not grpc.StatusCode.OK or sid != stack.fuzz_sid:
        assert after == before, f"refused {code} but the session changed"
    if stack.sent["Step"] % 8 == 0:
        stack.healthy_step()


@fuzz(200)
@given(data=st.data())
def test_fuzz_stream_steps(stack, data):
    obs = data.draw(st.lists(observations(stack), min_size=2, max_size=8))
    deadline = data.draw(st.sampled_from([0, 33, 500, 5000]))
    answered = 0

    def call():
        nonlocal answered
        reqs = (
            sg_pb2.StreamStepsRequest(session_id=stack.fuzz_sid, observation=o, deadline_ms=deadline)
            for o in obs
        )
        for _ in stack.sg.StreamSteps(reqs):
            answered += 1

    expect_ok_or_refusal(call)
    stack.count("StreamSteps", len(obs))
    before, after = stack.fuzz_after()
    assert after[0] == before[0] + answered
    stack.healthy_step()


@fuzz(900)
@given(req=open_requests())
def test_fuzz_open_session(stack, req):
    opened: list[str] = []

    def call():
        opened.append(stack.sg.OpenSession(req).session_id)

    code = expect_ok_or_refusal(call)
    stack.count("OpenSession")
    if code is grpc.StatusCode.OK:
        stack.sg.CloseSession(sg_pb2.CloseSessionRequest(session_id=opened[0]))
    if stack.sent["OpenSession"] % 8 == 0:
        stack.healthy_step()


@fuzz(1500)
@given(sid=_IDS, close=st.booleans())
def test_fuzz_get_and_close_session(stack, sid, close):
    if close:
        code = expect_ok_or_refusal(lambda: stack.sg.CloseSession(sg_pb2.CloseSessionRequest(session_id=sid)))
    else:
        code = expect_ok_or_refusal(lambda: stack.sg.GetSession(sg_pb2.GetSessionRequest(session_id=sid)))
    stack.count("CloseSession" if close else "GetSession")
    assert code in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.OK)
    if (stack.sent.get("GetSession", 0) + stack.sent.get("CloseSession", 0)) % 8 == 0:
        stack.healthy_step()


_REFERENCE: dict[str, np.ndarray] = {}


def _healthy_prediction(stack: Stack) -> None:
    """A valid PredictChunk keeps returning the same chunk for the same observation."""
    rng = np.random.default_rng(7)
    spec = stack.spec
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    obs = Observation(state=np.zeros(spec.state_size, np.float32), environment_state=None, images=images)
    chunk = decode_tensor(
        stack.inf.PredictChunk(inf_pb2.PredictChunkRequest(observation=encode_observation(obs))).chunk
    )
    ref = _REFERENCE.setdefault("chunk", np.array(chunk))
    np.testing.assert_allclose(chunk, ref, rtol=1e-5, atol=1e-6)


@fuzz(1400)
@given(data=st.data())
def test_fuzz_inference(stack, data):
    if data.draw(st.integers(0, 4)) == 0:
        pid = data.draw(st.one_of(st.just(""), st.just("tiny/act_cvae"), st.text(max_size=30)))
        expect_ok_or_refusal(lambda: stack.inf.GetPolicyInfo(inf_pb2.GetPolicyInfoRequest(policy_id=pid)))
        stack.count("GetPolicyInfo")
    else:
        pid = data.draw(st.one_of(st.just(""), st.just("tiny/act_cvae"), st.text(max_size=10)))
        req = inf_pb2.PredictChunkRequest(policy_id=pid, observation=data.draw(observations(stack)))
        if data.draw(st.integers(0, 9)) == 0:
            req.ClearField("observation")
        expect_ok_or_refusal(lambda: stack.inf.PredictChunk(req))
        stack.count("PredictChunk")
    n = stack.sent.get("GetPolicyInfo", 0) + stack.sent.get("PredictChunk", 0)
    if n % 16 == 0:
        _healthy_prediction(stack)


def test_the_servers_still_serve(stack):
    """Whatever ran before: both servers answer and the healthy session is undisturbed (the total
    of at least 10,000 generated requests is asserted when the module's stack is torn down)."""
    stack.healthy_step()
    _healthy_prediction(stack)
