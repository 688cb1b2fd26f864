"""The inference service over real gRPC with a real (tiny, seeded) ACT checkpoint."""

from __future__ import annotations

import asyncio

import grpc
import grpc.aio
import numpy as np
import pytest
from svc_helpers import TINY_POLICY

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from rewind.policies import load_policy
from services.common.channel import aio_channel
from services.common.convert import encode_observation
from services.common.tensors import decode_tensor
from services.inference.server import create_server
from services.inference.settings import InferenceSettings


@pytest.fixture
async def service():
    server = create_server(InferenceSettings(port=0, policies=str(TINY_POLICY), max_batch=8, max_wait_ms=20))
    await server.start()
    channel = aio_channel(server.address)
    yield inf_grpc.InferenceServiceStub(channel), server
    await channel.close()
    await server.stop(0)


def observation(spec, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    return Observation(
        state=rng.normal(size=spec.state_size).astype(np.float32), images=images, step_index=seed
    )


async def test_policy_info_and_predictions_match_the_policy(service):
    stub, _ = service
    policy = load_policy(TINY_POLICY)
    spec = policy.spec
    info = (await stub.GetPolicyInfo(inf_pb2.GetPolicyInfoRequest())).policy
    assert info.policy_id == spec.policy_id
    assert info.digest == spec.digest
    assert info.chunk_size == spec.chunk_size
    assert list(info.observation_spec.position_indices) == list(spec.position_indices)
    assert info.observation_spec.cameras[0].name == spec.cameras[0].name
    for encoding in (types_pb2.IMAGE_ENCODING_RAW_RGB8, types_pb2.IMAGE_ENCODING_PNG):
        obs = observation(spec, 1)
        resp = await stub.PredictChunk(
            inf_pb2.PredictChunkRequest(observation=encode_observation(obs, encoding=encoding))
        )
        chunk, feature = policy.predict_chunk(obs)
        np.testing.assert_allclose(decode_tensor(resp.chunk), chunk, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(decode_tensor(resp.feature), feature, rtol=1e-5, atol=1e-6)
        assert resp.policy_digest == spec.digest
        assert resp.infer_ms > 0


async def test_bad_observations_are_rejected_precisely(service):
    stub, _ = service
    spec = load_policy(TINY_POLICY).spec
    good = encode_observation(observation(spec, 2))

    async def code(obs: types_pb2.Observation, policy_id: str = "") -> grpc.StatusCode:
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await stub.PredictChunk(inf_pb2.PredictChunkRequest(policy_id=policy_id, observation=obs))
        return err.value.code()

    INV = grpc.StatusCode.INVALID_ARGUMENT
    assert await code(good, policy_id="nope") == grpc.StatusCode.NOT_FOUND
    bad = types_pb2.Observation()
    bad.CopyFrom(good)
    bad.state.shape[:] = [spec.state_size + 1]
    assert await code(bad) == INV
    nan = types_pb2.Observation()
    nan.CopyFrom(good)
    state = np.full(spec.state_size, np.nan, np.float32)
    nan.state.data = state.tobytes()
    assert await code(nan) == INV
    for mutate in (
        lambda o: o.images[0].__setattr__("encoding", types_pb2.IMAGE_ENCODING_UNSPECIFIED),
        lambda o: o.images[0].__setattr__("camera", "side"),
        lambda o: o.images[0].__setattr__("height", o.images[0].height + 1),
        lambda o: o.images[0].__setattr__("data", o.images[0].data[:-1]),
        lambda o: (
            o.images[0].__setattr__("encoding", types_pb2.IMAGE_ENCODING_PNG),
            o.images[0].__setattr__("data", b"not a png"),
        ),
        lambda o: o.ClearField("images"),
    ):
        obs = types_pb2.Observation()
        obs.CopyFrom(good)
        mutate(obs)
        assert await code(obs) == INV
    with pytest.raises(grpc.aio.AioRpcError) as err:
        await stub.GetPolicyInfo(inf_pb2.GetPolicyInfoRequest(policy_id="nope"))
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


async def test_concurrent_requests_are_batched(service):
    stub, server = service
    policy = load_policy(TINY_POLICY)
    obs = [observation(policy.spec, 10 + i) for i in range(16)]
    batcher = next(iter(server.batchers.values()))
    before = batcher.batches
    resps = await asyncio.gather(
        *(stub.PredictChunk(inf_pb2.PredictChunkRequest(observation=encode_observation(o))) for o in obs)
    )
    assert batcher.batches - before < len(obs)  # several requests shared a forward pass
    for o, r in zip(obs, resps, strict=True):
        chunk, _ = policy.predict_chunk(o)
        np.testing.assert_allclose(decode_tensor(r.chunk), chunk, rtol=1e-4, atol=1e-5)
