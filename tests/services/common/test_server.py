"""The shared gRPC bootstrap: a real aio server on port 0 with health, reflection and auth."""

import grpc
import grpc.aio
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from rewind.api.v1 import (
    inference_service_pb2,
    inference_service_pb2_grpc,
    safeguard_service_pb2,
    safeguard_service_pb2_grpc,
)
from services.common.auth import auth_metadata
from services.common.channel import aio_channel
from services.common.server import GrpcServer
from services.common.settings import GrpcServiceSettings

TOKEN = "s3cret-token"
INFERENCE = "rewind.api.v1.InferenceService"
SAFEGUARD = "rewind.api.v1.SafeguardService"


class EchoInference(inference_service_pb2_grpc.InferenceServiceServicer):
    """A test servicer: the bootstrap is under test here, not the inference logic."""

    async def GetPolicyInfo(self, request, context):
        return inference_service_pb2.GetPolicyInfoResponse(
            policy=inference_service_pb2.PolicyInfo(policy_id=request.policy_id or "default")
        )


class EchoSafeguard(safeguard_service_pb2_grpc.SafeguardServiceServicer):
    async def StreamSteps(self, request_iterator, context):
        async for req in request_iterator:
            yield safeguard_service_pb2.StreamStepsResponse()
            _ = req


@pytest.fixture
async def server():
    settings = GrpcServiceSettings(auth_token=TOKEN)
    srv = GrpcServer(settings)
    srv.add_service(
        inference_service_pb2_grpc.add_InferenceServiceServicer_to_server, EchoInference(), INFERENCE
    )
    srv.add_service(
        safeguard_service_pb2_grpc.add_SafeguardServiceServicer_to_server, EchoSafeguard(), SAFEGUARD
    )
    await srv.start()
    yield srv
    await srv.stop(0)


async def _health(channel, service=""):
    stub = health_pb2_grpc.HealthStub(channel)
    return (await stub.Check(health_pb2.HealthCheckRequest(service=service))).status


def test_default_bind_is_loopback():
    assert GrpcServiceSettings().host == "127.0.0.1"


async def test_binds_port_zero_to_a_real_port_on_loopback(server):
    assert server.port > 0
    assert server.address == f"127.0.0.1:{server.port}"


async def test_health_not_serving_until_ready_and_needs_no_token(server):
    async with aio_channel(server.address) as ch:
        assert await _health(ch) == health_pb2.HealthCheckResponse.NOT_SERVING
        assert await _health(ch, INFERENCE) == health_pb2.HealthCheckResponse.NOT_SERVING
        await server.set_serving()
        assert await _health(ch) == health_pb2.HealthCheckResponse.SERVING
        assert await _health(ch, INFERENCE) == health_pb2.HealthCheckResponse.SERVING
        await server.set_serving(False)
        assert await _health(ch, SAFEGUARD) == health_pb2.HealthCheckResponse.NOT_SERVING


async def test_missing_token_is_unauthenticated(server):
    async with aio_channel(server.address) as ch:
        stub = inference_service_pb2_grpc.InferenceServiceStub(ch)
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await stub.GetPolicyInfo(inference_service_pb2.GetPolicyInfoRequest())
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED


async def test_wrong_token_is_unauthenticated(server):
    async with aio_channel(server.address) as ch:
        stub = inference_service_pb2_grpc.InferenceServiceStub(ch)
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await stub.GetPolicyInfo(
                inference_service_pb2.GetPolicyInfoRequest(), metadata=auth_metadata("nope")
            )
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert "bearer token" in (err.value.details() or "")


async def test_right_token_passes(server):
    async with aio_channel(server.address) as ch:
        stub = inference_service_pb2_grpc.InferenceServiceStub(ch)
        resp = await stub.GetPolicyInfo(
            inference_service_pb2.GetPolicyInfoRequest(policy_id="p1"), metadata=auth_metadata(TOKEN)
        )
        assert resp.policy.policy_id == "p1"


async def test_streaming_rpc_is_guarded_too(server):
    async with aio_channel(server.address) as ch:
        stub = safeguard_service_pb2_grpc.SafeguardServiceStub(ch)

        async def one():
            yield safeguard_service_pb2.StreamStepsRequest(session_id="x")

        with pytest.raises(grpc.aio.AioRpcError) as err:
            async for _ in stub.StreamSteps(one()):
                pass
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        got = [r async for r in stub.StreamSteps(one(), metadata=auth_metadata(TOKEN))]
        assert len(got) == 1


async def test_reflection_lists_services(server):
    async with aio_channel(server.address) as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)

        async def req():
            yield reflection_pb2.ServerReflectionRequest(list_services="")

        names = set()
        async for resp in stub.ServerReflectionInfo(req(), metadata=auth_metadata(TOKEN)):
            names |= {s.name for s in resp.list_services_response.service}
        assert {INFERENCE, SAFEGUARD, "grpc.health.v1.Health"} <= names


async def test_oversized_message_is_rejected():
    srv = GrpcServer(GrpcServiceSettings(max_message_bytes=1024))
    srv.add_service(
        inference_service_pb2_grpc.add_InferenceServiceServicer_to_server, EchoInference(), INFERENCE
    )
    await srv.start()
    try:
        async with aio_channel(srv.address) as ch:
            stub = inference_service_pb2_grpc.InferenceServiceStub(ch)
            with pytest.raises(grpc.aio.AioRpcError) as err:
                await stub.GetPolicyInfo(inference_service_pb2.GetPolicyInfoRequest(policy_id="x" * 4096))
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        await srv.stop(0)


async def test_no_token_configured_means_open(tmp_path):
    srv = GrpcServer(GrpcServiceSettings())
    srv.add_service(
        inference_service_pb2_grpc.add_InferenceServiceServicer_to_server, EchoInference(), INFERENCE
    )
    await srv.start()
    try:
        async with aio_channel(srv.address) as ch:
            stub = inference_service_pb2_grpc.InferenceServiceStub(ch)
            assert (await stub.GetPolicyInfo(inference_service_pb2.GetPolicyInfoRequest())).policy.policy_id
    finally:
        await srv.stop(0)


def test_settings_read_their_env_prefix(monkeypatch):
    from pydantic_settings import SettingsConfigDict

    class DemoSettings(GrpcServiceSettings):
        model_config = SettingsConfigDict(env_prefix="REWIND_DEMO_", extra="ignore")

    monkeypatch.setenv("REWIND_DEMO_PORT", "5123")
    monkeypatch.setenv("REWIND_DEMO_AUTH_TOKEN", "abc")
    s = DemoSettings()
    assert s.port == 5123
    assert s.auth_token is not None
    assert s.auth_token.get_secret_value() == "abc"
    assert "abc" not in repr(s)
