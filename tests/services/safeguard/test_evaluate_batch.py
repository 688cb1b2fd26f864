"""EvaluateBatch / StreamEvaluateBatch over real gRPC (port 0), memory store and a real Redis: many
robots' steps in one message give each robot exactly the decisions of its own core; a failed item
is reported with its own code and changes nothing, while the other items are answered; a malformed
batch is refused whole."""

from __future__ import annotations

import contextlib

import grpc
import grpc.aio
import numpy as np
import pytest
from svc_helpers import assert_same, episode, local_setup, reference

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from services.common.channel import aio_channel
from services.common.tensors import encode_tensor
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

DIGEST = "ef" * 32
ROBOTS = 3
STEPS = 70


@pytest.fixture
def setup(tmp_path):
    return local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)


@contextlib.asynccontextmanager
async def _serving(setup, state_url: str = "memory://"):  # type: ignore[no-untyped-def]
    """A real safeguard on port 0 and a stub to it."""
    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root, state_url=state_url))
    await server.start()
    channel = aio_channel(server.address)
    try:
        yield server, sg_grpc.SafeguardServiceStub(channel)
    finally:
        await channel.close()
        await server.stop(0)


def batch(sids, t: int, items) -> sg_pb2.EvaluateBatchRequest:  # type: ignore[no-untyped-def]
    """One message: robot i's step ``t`` is ``items[i]`` = (chunk, feature, proprio)."""
    return sg_pb2.EvaluateBatchRequest(
        session_ids=list(sids),
        step_indices=[t] * len(sids),
        chunks=encode_tensor(np.stack([c for c, _, _ in items])),
        features=encode_tensor(np.stack([f for _, f, _ in items])),
        proprios=encode_tensor(np.stack([p for _, _, p in items])),
    )


def stream_batch(req: sg_pb2.EvaluateBatchRequest) -> sg_pb2.StreamEvaluateBatchRequest:
    # The same fields and numbers: the wire bytes are interchangeable.
    return sg_pb2.StreamEvaluateBatchRequest.FromString(req.SerializeToString())


def _closed_port() -> int:
    import socket

    with socket.socket() as sock:  # bound, then released: nothing listens there
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


async def _open(stub, n: int) -> list[str]:  # type: ignore[no-untyped-def]
    req = sg_pb2.OpenSessionRequest(robot_id="arm", checkpoint_db="db", calibration="cal", mode=1)
    return [(await stub.OpenSession(req)).session_id for _ in range(n)]


async def _steps(stub, sid: str) -> int:  # type: ignore[no-untyped-def]
    return int((await stub.GetSession(sg_pb2.GetSessionRequest(session_id=sid))).session.summary.steps)


@pytest.mark.parametrize("store", ["memory", "redis"])
async def test_a_batch_gives_every_robot_its_own_cores_decisions(setup, store, request):
    url = "memory://" if store == "memory" else request.getfixturevalue("redis_server").url
    async with _serving(setup, url) as (_server, stub):
        sids = await _open(stub, ROBOTS)
        # Different episodes per robot: robot 1 fails (a TIDE jump) at step 30, robot 2 at 45.
        eps = [episode(setup, STEPS, seed=r, jump_at=(None, 30, 45)[r]) for r in range(ROBOTS)]
        refs = [reference(setup, ep) for ep in eps]

        async def requests(lo: int, hi: int):  # type: ignore[no-untyped-def]
            for t in range(lo, hi):
                yield stream_batch(batch(sids, t, [ep[t] for ep in eps]))

        answers = [r async for r in stub.StreamEvaluateBatch(requests(0, 60))]
        for t in range(60, STEPS):  # the unary call continues the same sessions
            answers.append(await stub.EvaluateBatch(batch(sids, t, [ep[t] for ep in eps])))
        assert len(answers) == STEPS
        for t, resp in enumerate(answers):
            assert not resp.errors
            assert len(resp.decisions) == ROBOTS
            for r in range(ROBOTS):
                assert_same(resp.decisions[r], refs[r][t], similarities=True)
                assert resp.decisions[r].step_index == t
        kinds = [[resp.decisions[r].kind for resp in answers] for r in range(ROBOTS)]
        assert types_pb2.DECISION_KIND_RESPAWN not in kinds[0]
        assert types_pb2.DECISION_KIND_RESPAWN in kinds[1]
        assert types_pb2.DECISION_KIND_RESPAWN in kinds[2]
        assert [await _steps(stub, s) for s in sids] == [STEPS] * ROBOTS


async def test_a_failed_item_is_reported_alone_and_changes_nothing(setup):
    async with _serving(setup) as (_server, stub):
        sids = await _open(stub, 3)
        ep = episode(setup, 4)
        first = await stub.EvaluateBatch(batch(sids, 0, [ep[0]] * 3))
        assert not first.errors
        c, f, p = ep[1]
        nan = c.copy()
        nan[0, 0] = np.nan
        items = [(c, f, p), (nan, f, p), (c, f, p), (c, f, p), (c, f, p)]
        ids = [sids[0], sids[1], "no-such-session", sids[0], sids[2]]
        req = batch(ids, 1, items)
        req.step_indices[4] = 0  # a retried step of robot 2
        resp = await stub.EvaluateBatch(req)
        codes = {e.index: e.code for e in resp.errors}
        assert codes == {
            1: grpc.StatusCode.INVALID_ARGUMENT.value[0],  # NaN in its chunk
            2: grpc.StatusCode.NOT_FOUND.value[0],
            3: grpc.StatusCode.INVALID_ARGUMENT.value[0],  # robot 0 twice in one batch
            4: grpc.StatusCode.ABORTED.value[0],
        }
        messages = {e.index: e.message for e in resp.errors}
        assert "NaN" in messages[1]
        assert "twice" in messages[3]
        assert "step_index 0" in messages[4]
        assert len(resp.decisions) == 5
        assert resp.decisions[0].kind == types_pb2.DECISION_KIND_ACT
        assert resp.decisions[0].step_index == 1
        for i in (1, 2, 3, 4):  # no decision: that robot holds
            assert resp.decisions[i].kind == types_pb2.DECISION_KIND_UNSPECIFIED
        assert [await _steps(stub, s) for s in sids] == [2, 1, 1]
        # The refused robots go on from where they were.
        again = await stub.EvaluateBatch(batch(sids[1:], 1, [ep[1], ep[1]]))
        assert not again.errors
        assert [d.step_index for d in again.decisions] == [1, 1]


async def test_a_malformed_batch_is_refused_whole(setup):
    async with _serving(setup) as (_server, stub):
        sids = await _open(stub, 2)
        ep = episode(setup, 2)
        bad_count = batch(sids, 0, [ep[0]] * 2)
        del bad_count.step_indices[1]
        bad_shape = batch(sids, 0, [ep[0]] * 2)
        bad_shape.features.CopyFrom(encode_tensor(np.zeros((3, setup.feature_dim), np.float32)))
        bad_dims = batch(sids, 0, [ep[0]] * 2)
        bad_dims.chunks.CopyFrom(encode_tensor(np.zeros((2, setup.chunk_size, 5), np.float32)))
        missing = batch(sids, 0, [ep[0]] * 2)
        missing.ClearField("proprios")
        for req, word in ((bad_count, "step_indices"), (bad_shape, "features"), (missing, "proprios")):
            with pytest.raises(grpc.aio.AioRpcError) as err:
                await stub.EvaluateBatch(req)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert word in (err.value.details() or "")

            async def one(r=req):  # type: ignore[no-untyped-def]
                yield stream_batch(r)

            with pytest.raises(grpc.aio.AioRpcError) as err:
                _ = [x async for x in stub.StreamEvaluateBatch(one())]
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        # An empty batch is answered empty.
        empty = sg_pb2.EvaluateBatchRequest(
            chunks=encode_tensor(np.zeros((0, setup.chunk_size, setup.action_dim), np.float32)),
            features=encode_tensor(np.zeros((0, setup.feature_dim), np.float32)),
            proprios=encode_tensor(np.zeros((0, setup.action_dim), np.float32)),
        )
        answer = await stub.EvaluateBatch(empty)
        assert not answer.decisions
        assert not answer.errors
        # A chunk of the wrong action dimension fails each item as its own Evaluate would.
        resp = await stub.EvaluateBatch(bad_dims)
        assert [e.code for e in resp.errors] == [grpc.StatusCode.INVALID_ARGUMENT.value[0]] * 2
        assert "chunk" in resp.errors[0].message
        assert [await _steps(stub, s) for s in sids] == [0, 0]


async def test_the_fleet_client_gives_each_robot_its_decision_or_its_own_error(setup):
    """clients.fleet.BatchEvaluator: validated decisions equal to each robot's core, a refused
    robot's error alone, and every robot an error when the call misses its deadline."""
    import asyncio

    from clients.fleet import BatchEvaluator
    from clients.robot.control import DecisionKind
    from clients.robot.safeguard import SafeguardError

    async with _serving(setup) as (server, stub):
        with grpc.insecure_channel(server.address) as sync:
            sids = await _open(stub, 2)
            eps = [episode(setup, 50, seed=r, jump_at=(None, 30)[r]) for r in range(2)]
            refs = [reference(setup, ep) for ep in eps]
            fleet = BatchEvaluator(sync, setup.action_dim)

            def call(t: int, ids=sids, deadline_s: float = 10.0):  # type: ignore[no-untyped-def]
                items = [ep[t] for ep in eps]
                return fleet.evaluate(
                    ids, [t, t], [c for c, _, _ in items], [f for _, f, _ in items], [p for _, _, p in items],
                    deadline_s=deadline_s,
                )  # fmt: skip

            kinds = set()
            for t in range(50):
                answers = await asyncio.to_thread(call, t)
                for r in range(2):
                    d = answers[r]
                    assert not isinstance(d, SafeguardError), d
                    assert d.kind.name == refs[r][t].kind.name
                    assert d.step_index == t
                    if d.action is not None:
                        np.testing.assert_array_equal(d.action, refs[r][t].action)
                    kinds.add((r, d.kind))
            assert (1, DecisionKind.RESPAWN) in kinds
            assert (0, DecisionKind.RESPAWN) not in kinds
            # Robot 0 repeats step 49 (ABORTED), the second item names no session (NOT_FOUND): each
            # gets its own error.
            answers = await asyncio.to_thread(call, 49, [sids[0], "no-such-session"])
            assert isinstance(answers[1], SafeguardError)
            assert "NOT_FOUND" in str(answers[1])
            assert isinstance(answers[0], SafeguardError)
            assert "ABORTED" in str(answers[0])
            # A safeguard that cannot be reached: every robot of the batch gets an error (and holds).
            with grpc.insecure_channel(f"127.0.0.1:{_closed_port()}") as dead:
                lost = BatchEvaluator(dead, setup.action_dim)
                c, f, p = eps[0][0]
                answers = await asyncio.to_thread(
                    lost.evaluate, sids, [0, 0], [c, c], [f, f], [p, p], deadline_s=0.5
                )
            assert len(answers) == 2
            for a in answers:
                assert isinstance(a, SafeguardError)
                assert "EvaluateBatch failed" in str(a)
