"""Service benchmarks -> results/services_bench.json (``python -m benchmarks.services_bench``).

Every server runs as its own process (``python -m services.<name>``) on loopback; the load
generator (``--generators`` processes, each an asyncio loop driving its share of the robots) runs
on the same machine, so it competes with the servers for CPU and the numbers are pessimistic for
a deployment where the robots are other machines. The 1-minute load average at the start and the
end is recorded: rerun on a quiet machine for numbers that describe the safeguard alone.

Per store (memory, Redis) and call style (unary ``Evaluate``; one ``StreamEvaluate`` stream per
robot; ``StreamEvaluateBatch`` carrying ``BATCH`` robots per message, as a policy server that runs
one batched forward pass for its robots sends them), with an Evaluate-only safeguard (no inference target) and synthetic artifacts (K 50, D 14,
d 128, 4 slots), i.e. the safeguard's own overhead:

- cpu_us_per_decision: CPU time (user + system, the safeguard process and its children, from
  /proc) over the decisions it made, with ``--cpu-sessions`` robots at 30 Hz. The Redis server's
  own CPU per decision is recorded beside it (redis_server_cpu_us_per_decision).
- sessions_30hz: the largest number of robots at 30 Hz each for which at most 0.1% of decisions
  came later than 33 ms after the robot's tick (the tick, not the send: a load generator that
  falls behind counts against the result). Found by doubling, then bisecting to 10 robots.
- grpc_floor_cpu_us_per_decision: the same load against `benchmarks.grpc_floor`, the
  safeguard's RPCs on the same aio server with handlers that answer a constant decision: what
  the transport alone costs per decision, per call style, the lowest any Python handler behind
  it can reach; grpc_floor_sessions_30hz: the robots it serves at 30 Hz over one stream each.
- workers: the Redis stream figures with 1 and with 2 worker processes on one port.
- replicas: two safeguard processes on one Redis, each robot's steps alternating between them,
  against one in-process core fed the same steps: identical decisions, no step lost or twice.
- step: one ``Evaluate`` round trip at a time (memory p50/p99, Redis p99).
- tick: one ``Step`` including inference of the shipped default policy (pick_place/act, with its
  shipped checkpoint DB and smoothed calibration), fed real sim observations of the task.
- inference_batching_speedup_32: throughput with 32 concurrent clients / one request at a time.

``--quick`` is a smoke run (seconds per probe, small counts) that writes wherever ``--out`` says
and leaves the README alone; the full run writes results/services_bench.json and regenerates the
README's services table from it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.commands.localstack import ServiceProcess, free_port, stage_artifacts, wait_grpc_serving
from rewind.conformal import Calibration, CalibrationMode
from rewind.observation import Observation
from rewind.safeguard import SafeguardConfig, SafeguardSession
from rewind.templates import CheckpointDB, normalize_rows
from rewind.tide import TideSettings
from services.common.channel import aio_channel, sync_channel
from services.common.convert import encode_observation
from services.common.tensors import decode_tensor, encode_tensor

REPO = Path(__file__).resolve().parents[1]
log = logging.getLogger("services_bench")
K, D, FD = 50, 14, 128
LATE_MS = 33.0
LATE_FRACTION = 0.001
STYLES = ("memory_stream", "redis_stream", "memory_unary", "redis_unary", "memory_batch", "redis_batch")
BATCH = 32  # robots per EvaluateBatch message (one policy server's batched forward pass)


@dataclass(frozen=True)
class Plan:
    """How long and how large: the full run, or ``--quick``."""

    cpu_sessions: int = 100
    cpu_seconds: float = 8.0
    probe_seconds: float = 4.0
    probe_start: int = 20
    probe_cap: int = 640  # each robot holds its prebuilt requests: ~0.5 MB per 4 s probe
    probe_step: int = 10
    step_calls: int = 3000
    tick_observations: int = 650
    throughput_seconds: float = 4.0
    replica_robots: int = 4
    replica_steps: int = 90

    @classmethod
    def quick(cls) -> Plan:
        return cls(
            cpu_sessions=10, cpu_seconds=1.5, probe_seconds=1.0, probe_start=10, probe_cap=20,
            probe_step=10, step_calls=200, tick_observations=120, throughput_seconds=1.0,
            replica_robots=2, replica_steps=50,
        )  # fmt: skip


def _percentiles(ms: list[float]) -> tuple[float, float]:
    a = np.asarray(ms)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _spawn(
    name: str, module: str, env: dict[str, str], log_dir: Path, listeners: int = 1
) -> tuple[ServiceProcess, str]:
    """Start ``python -m module`` with its log in a file (a pipe nobody reads would fill and block
    the server mid-run) and wait until its health service reports SERVING (and, for workers,
    until all ``listeners`` processes listen: connections made before go to the first)."""
    prefix = module.split(".")[-1].upper()
    port = free_port()
    proc = ServiceProcess(name, module, {**env, f"REWIND_{prefix}_PORT": str(port)}, log_dir)
    address = f"127.0.0.1:{port}"
    try:
        wait_grpc_serving(proc, address, timeout_s=120)
        deadline = time.monotonic() + 120
        while proc.log_path.read_text().count('"grpc server listening"') < listeners:
            proc.check_alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{name}: not all {listeners} workers listen (log: {proc.log_path})")
            time.sleep(0.2)
    except Exception:
        proc.stop()
        raise
    return proc, address


def tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` and its live descendants (workers), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    stats: dict[int, tuple[int, float]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            text = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2 :].split()
        stats[int(entry)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += stats.get(p, (0, 0.0))[1]
        todo += [c for c, (ppid, _) in stats.items() if ppid == p]
    return total


def _artifacts(root: Path, digest: str) -> tuple[Calibration, Calibration, CheckpointDB]:
    """A never-alarming calibration ("cal": the steady state, for load), one that alarms on the
    replica episodes' jump ("cal_alarm": respawns, so that equality means something), one DB."""
    cals = []
    for name, threshold in (("cal", 1e9), ("cal_alarm", 0.05)):
        cal = Calibration(
            mode=CalibrationMode.POOLED, alpha=0.01, n_scores=1000, threshold=threshold, trim=0,
            tide=TideSettings(action_scale=np.ones(D, np.float32)), chunk_size=K, policy_digest=digest,
        )  # fmt: skip
        (root / "calibrations" / name).mkdir(parents=True)
        (root / "calibrations" / name / "calibration.json").write_text(cal.to_json() + "\n")
        cals.append(Calibration.from_json(cal.to_json()))  # as the service reads it
    rng = np.random.default_rng(0)
    db = CheckpointDB(tuple(f"slot{i}" for i in range(4)), normalize_rows(rng.normal(size=(4, FD))), digest)
    db.save(root / "checkpoint-dbs" / "db")
    return cals[0], cals[1], CheckpointDB.load(root / "checkpoint-dbs" / "db")


def _eval_requests(sid: str, n: int, offset: int = 0) -> list[sg_pb2.EvaluateRequest]:
    rng = np.random.default_rng(1)
    out = []
    for t in range(n):
        chunk = np.sin((t + np.arange(K))[:, None] / 30.0 + np.arange(D)).astype(np.float32)
        out.append(
            sg_pb2.EvaluateRequest(
                session_id=sid, step_index=offset + t, chunk=encode_tensor(chunk),
                feature=encode_tensor(rng.normal(size=FD).astype(np.float32)), proprio=encode_tensor(chunk[0]),
            )
        )  # fmt: skip
    return out


def _batch_requests(
    group: list[list[sg_pb2.EvaluateRequest]], steps: int
) -> list[sg_pb2.StreamEvaluateBatchRequest]:
    """The EvaluateBatch messages of a group of robots: message t holds every robot's step t."""
    out = []
    for t in range(steps):
        items = [rs[t] for rs in group]
        out.append(
            sg_pb2.StreamEvaluateBatchRequest(
                session_ids=[r.session_id for r in items], step_indices=[r.step_index for r in items],
                chunks=encode_tensor(np.stack([decode_tensor(r.chunk) for r in items])),
                features=encode_tensor(np.stack([decode_tensor(r.feature) for r in items])),
                proprios=encode_tensor(np.stack([decode_tensor(r.proprio) for r in items])),
            )
        )  # fmt: skip
    return out


def _open(stub: sg_grpc.SafeguardServiceStub, calibration: str = "cal") -> str:
    req = sg_pb2.OpenSessionRequest(
        robot_id="bench", checkpoint_db="db", calibration=calibration, mode=sg_pb2.SESSION_MODE_GUARD
    )
    return str(stub.OpenSession(req).session_id)


def bench_step(address: str, n: int = 3000) -> tuple[float, float]:
    with sync_channel(address) as ch:
        stub = sg_grpc.SafeguardServiceStub(ch)
        sid = _open(stub)
        reqs = _eval_requests(sid, n + 200)
        for r in reqs[:200]:  # warm-up
            stub.Evaluate(r)
        ms = []
        for r in reqs[200:]:
            t0 = time.perf_counter()
            stub.Evaluate(r)
            ms.append((time.perf_counter() - t0) * 1000)
    return _percentiles(ms)


WARMUP_STEPS = 15  # the first half second of each robot is not timed (connections, caches)


async def _open_async(stub: sg_grpc.SafeguardServiceStub, req: sg_pb2.OpenSessionRequest) -> str:
    """OpenSession, tried again on UNAVAILABLE: on a loaded machine the store can miss its
    0.25 s timeout once; opening is not what is measured."""
    import grpc.aio

    for attempt in range(5):
        try:
            return str((await stub.OpenSession(req, timeout=30)).session_id)
        except grpc.aio.AioRpcError as exc:
            if exc.code() is not grpc.StatusCode.UNAVAILABLE or attempt == 4:
                raise
            await asyncio.sleep(0.2)
    raise AssertionError("unreachable")


def _generator(address: str, robots: int, seconds: float, style: str, conn: Any) -> None:
    """A load-generator process: open ``robots`` sessions, say ready, start at the wall time the
    parent sends, then send back the lateness of every timed decision (ms after the robot's tick)."""
    try:
        asyncio.run(_generate(address, robots, seconds, style, conn))
    except Exception as exc:  # the parent reports it; a traceback in a child is lost
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


async def _generate(address: str, robots: int, seconds: float, style: str, conn: Any) -> None:
    import grpc
    import grpc.aio

    period = 1 / 30
    n_channels = max(1, min(robots, 16))
    # One connection per channel (no shared subchannel): with workers, the kernel hands each
    # connection to one worker, so the robots must not all share one.
    channels = [
        grpc.aio.insecure_channel(address, options=[("grpc.use_local_subchannel_pool", 1)])
        for _ in range(n_channels)
    ]
    stubs = [sg_grpc.SafeguardServiceStub(ch) for ch in channels]
    try:
        sids = []
        for i in range(robots):
            req = sg_pb2.OpenSessionRequest(
                robot_id=f"r{i}", checkpoint_db="db", calibration="cal", mode=sg_pb2.SESSION_MODE_GUARD
            )
            sids.append(await _open_async(stubs[i % n_channels], req))
        steps = int(seconds * 30) + WARMUP_STEPS
        # Built before the clock starts so that building them never stalls the event loop mid-run.
        all_reqs: list[list[Any]] = [_eval_requests(sid, steps) for sid in sids]
        if style == "stream":
            all_reqs = [
                [sg_pb2.StreamEvaluateRequest.FromString(r.SerializeToString()) for r in rs]
                for rs in all_reqs
            ]
        elif style == "batch":  # one message per tick for each group of BATCH robots
            all_reqs = [_batch_requests(all_reqs[g : g + BATCH], steps) for g in range(0, robots, BATCH)]
        conn.send(("ready",))
        start_wall = conn.recv()
        t_start = time.perf_counter() + (start_wall - time.time())
        late_ms: list[float] = []
        errors: list[str] = []

        senders = len(all_reqs)  # robots, or batches of robots

        async def robot(i: int, reqs: list[Any]) -> None:
            stub = stubs[i % n_channels]
            start = t_start + i * period / senders  # spread the senders over the period
            call: Any = None
            if style == "stream":
                call = stub.StreamEvaluate()  # type: ignore[call-arg]
            elif style == "batch":
                call = stub.StreamEvaluateBatch()  # type: ignore[call-arg]
            answered = len(reqs[0].session_ids) if style == "batch" else 1  # decisions per reply
            try:
                for t, r in enumerate(reqs):
                    due = start + t * period
                    delay = due - time.perf_counter()
                    if delay > 0:
                        await asyncio.sleep(delay)  # the 30 Hz clock of the simulated robot
                    if call is None:
                        await stub.Evaluate(r, timeout=10)
                    else:
                        await call.write(r)  # StreamEvaluateRequest mirrors EvaluateRequest
                        reply = await call.read()
                        if style == "batch" and reply.errors:
                            errors.extend(f"item {e.index}: {e.message}" for e in reply.errors)
                    if t >= WARMUP_STEPS:
                        late_ms.extend([(time.perf_counter() - due) * 1000] * answered)
                if call is not None:
                    await call.done_writing()
            except grpc.aio.AioRpcError as exc:
                errors.append(f"{exc.code().name}: {exc.details()}")

        await asyncio.gather(*(robot(i, r) for i, r in enumerate(all_reqs)))
        conn.send(("done", np.asarray(late_ms, dtype=np.float32).tobytes(), robots * steps, errors))
        for i, sid in enumerate(sids):
            with contextlib.suppress(grpc.aio.AioRpcError):  # an abandoned session expires anyway
                await stubs[i % n_channels].CloseSession(
                    sg_pb2.CloseSessionRequest(session_id=sid), timeout=30
                )
    finally:
        for ch in channels:
            await ch.close()


@dataclass(frozen=True)
class Load:
    """One run of n robots at 30 Hz: lateness of every timed decision (ms after its tick), the
    decisions made, and the CPU seconds the safeguard (and Redis) spent meanwhile."""

    robots: int
    late_ms: np.ndarray
    decisions: int
    cpu_s: float
    redis_cpu_s: float
    errors: list[str]

    @property
    def ok(self) -> bool:
        return not self.errors and self.late_fraction <= LATE_FRACTION

    @property
    def late_fraction(self) -> float:
        return float(np.mean(self.late_ms > LATE_MS)) if self.late_ms.size else 1.0

    @property
    def p99_ms(self) -> float:
        return float(np.percentile(self.late_ms, 99)) if self.late_ms.size else math.nan


def run_load(
    address: str, robots: int, seconds: float, style: str, *, server_pid: int, redis_pid: int | None,
    generators: int,
) -> Load:  # fmt: skip
    ctx = mp.get_context("spawn")
    shares = [robots // generators + (g < robots % generators) for g in range(generators)]
    pipes, procs = [], []
    for share in shares:
        if share == 0:
            continue
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_generator, args=(address, share, seconds, style, child), daemon=True)
        p.start()
        pipes.append(parent)
        procs.append(p)
    try:
        for c in pipes:
            msg = c.recv()
            if msg[0] != "ready":
                raise RuntimeError(f"load generator failed: {msg[1]}")
        cpu0 = tree_cpu_s(server_pid)
        redis0 = tree_cpu_s(redis_pid) if redis_pid else 0.0
        start = time.time() + 0.3
        for c in pipes:
            c.send(start)
        late: list[np.ndarray] = []
        decisions = 0
        errors: list[str] = []
        for c in pipes:
            msg = c.recv()
            if msg[0] != "done":
                raise RuntimeError(f"load generator failed: {msg[1]}")
            late.append(np.frombuffer(msg[1], dtype=np.float32))
            decisions += int(msg[2])
            errors += msg[3]
        cpu = tree_cpu_s(server_pid) - cpu0
        redis_cpu = (tree_cpu_s(redis_pid) - redis0) if redis_pid else 0.0
    finally:
        for p in procs:
            p.join(timeout=60)
            if p.is_alive():
                p.kill()
    return Load(robots, np.concatenate(late) if late else np.zeros(0), decisions, cpu, redis_cpu, errors)


def largest_served(probe: Any, plan: Plan) -> tuple[int, float]:
    """The largest robot count ``probe(n) -> Load`` serves (``Load.ok``): doubling from
    ``probe_start``, then bisecting to ``probe_step``. Returns it and its p99 lateness."""
    found: dict[int, Load] = {}

    def ok(n: int) -> bool:
        load = found[n] = probe(n)
        log.info("  %4d robots: %.3f%% late (p99 %.2f ms after the tick)%s", n, 100 * load.late_fraction,
                 load.p99_ms, f", errors: {load.errors[:2]}" if load.errors else "")  # fmt: skip
        return load.ok

    lo, n = 0, plan.probe_start
    hi = None
    while n <= plan.probe_cap:
        if ok(n):
            lo, n = n, n * 2
        else:
            hi = n
            break
    if hi is not None:
        while hi - lo > plan.probe_step:
            mid = max(plan.probe_step, (lo + hi) // 2 // plan.probe_step * plan.probe_step)
            if mid <= lo or mid >= hi:
                break
            if ok(mid):
                lo = mid
            else:
                hi = mid
    return lo, (found[lo].p99_ms if lo else math.nan)


def _replica_steps(db: CheckpointDB, n: int, jump_at: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Synthetic steps whose chunks agree until ``jump_at``, then shift (a TIDE spike, so the
    session alarms and respawns); features peak on slot 0 early on."""
    rng = np.random.default_rng(7)
    t0 = db.templates[0]
    out = []
    for t in range(n):
        # Small, slow motions: the respawn back to a checkpoint fits the speed limits.
        chunk = (0.05 * np.sin((t + np.arange(K))[:, None] / 30.0 + np.arange(D)[None, :])).astype(np.float32)
        if t >= jump_at:
            chunk = chunk + 0.4
        w = max(0.0, 1.0 - abs(t - 5) / 10.0)
        feature = (w * t0 + (1 - w) * rng.normal(size=FD) * 0.3 + 0.01).astype(np.float32)
        out.append((chunk, feature, chunk[0].copy()))
    return out


async def check_replicas(
    addresses: list[str], cal: Calibration, db: CheckpointDB, plan: Plan, redis_url: str
) -> dict[str, Any]:
    """Each robot's step t goes to replica (robot + t) % len(addresses); every decision is
    compared with one in-process core's, and the store's trace must hold every step once."""
    import grpc
    import grpc.aio

    from services.safeguard.redis_store import RedisSessionStore

    n = plan.replica_steps
    steps = _replica_steps(db, n, jump_at=2 * n // 3)
    core = SafeguardSession(SafeguardConfig(), cal, db)
    ref = [core.step(*s) for s in steps]
    channels = [
        grpc.aio.insecure_channel(a, options=[("grpc.use_local_subchannel_pool", 1)]) for a in addresses
    ]
    stubs = [sg_grpc.SafeguardServiceStub(ch) for ch in channels]
    mismatches, errors = 0, []
    sids: list[str] = []
    try:
        for r in range(plan.replica_robots):
            req = sg_pb2.OpenSessionRequest(
                robot_id=f"replica{r}",
                checkpoint_db="db",
                calibration="cal_alarm",
                mode=sg_pb2.SESSION_MODE_GUARD,
            )
            sids.append(await _open_async(stubs[r % len(stubs)], req))

        async def robot(r: int) -> None:
            nonlocal mismatches
            for t, (c, f, p) in enumerate(steps):
                req = sg_pb2.EvaluateRequest(
                    session_id=sids[r], step_index=t, chunk=encode_tensor(c), feature=encode_tensor(f),
                    proprio=encode_tensor(p),
                )  # fmt: skip
                try:
                    d = (await stubs[(r + t) % len(stubs)].Evaluate(req, timeout=30)).decision
                except grpc.aio.AioRpcError as exc:
                    errors.append(f"robot {r} step {t}: {exc.code().name}: {exc.details()}")
                    return
                want = ref[t]
                same_tide = (math.isnan(d.tide) and math.isnan(want.tide)) or d.tide == want.tide
                if (
                    d.kind != int(want.kind)
                    or not same_tide
                    or not np.array_equal(decode_tensor(d.action), want.action)
                ):
                    mismatches += 1

        await asyncio.gather(*(robot(r) for r in range(plan.replica_robots)))
        store = RedisSessionStore(redis_url, ttl_s=60, trace_length=100_000)
        try:
            traces = [[e.step_index for e in await store.trace(sid)] for sid in sids]
            complete = all(t == list(range(n)) for t in traces)
        finally:
            await store.close()
        for sid in sids:
            with contextlib.suppress(grpc.aio.AioRpcError):
                await stubs[0].CloseSession(sg_pb2.CloseSessionRequest(session_id=sid), timeout=30)
    finally:
        for ch in channels:
            await ch.close()
    respawns = sum(x.respawn is not None for x in ref)
    return {
        "replicas": len(addresses),
        "robots": plan.replica_robots,
        "steps_per_robot": n,
        "decisions": plan.replica_robots * n,
        "respawns_per_robot": respawns,
        "mismatches": mismatches,
        "errors": errors[:5],
        "trace_complete": complete,
        "identical": mismatches == 0 and not errors and complete and respawns > 0,
    }


def _sim_observations(n: int) -> list[Observation]:
    """n observations of pick_place as the scripted expert drives it (episodes back to back)."""
    from rewind.sim import make_env
    from rewind.sim.experts import make_expert

    out: list[Observation] = []
    with make_env("pick_place") as env:
        seed = 0
        while len(out) < n:
            obs = env.reset(seed)
            expert = make_expert("pick_place", env)
            expert.reset(obs)
            done = False
            while not done and len(out) < n:
                out.append(obs)
                obs, _r, term, trunc, _info = env.step(expert.act(obs))
                done = term or trunc
            seed += 1
    return out


def bench_tick(address: str, observations: list[Observation], db: str, cal: str) -> tuple[float, float]:
    warmup = min(50, len(observations) // 4)
    with sync_channel(address) as ch:
        stub = sg_grpc.SafeguardServiceStub(ch)
        sid = stub.OpenSession(
            sg_pb2.OpenSessionRequest(
                robot_id="bench", checkpoint_db=db, calibration=cal, mode=sg_pb2.SESSION_MODE_GUARD
            )
        ).session_id
        msgs = []
        for t, o in enumerate(observations):
            m = encode_observation(o)
            m.step_index = t
            msgs.append(m)
        ms = []
        for t, m in enumerate(msgs):
            t0 = time.perf_counter()
            stub.Step(sg_pb2.StepRequest(session_id=sid, observation=m, deadline_ms=1000))
            if t >= warmup:
                ms.append((time.perf_counter() - t0) * 1000)
    return _percentiles(ms)


async def _inference_throughput(
    address: str, clients: int, observation: Observation, seconds: float = 4.0
) -> float:
    async with aio_channel(address) as ch:
        stub = inf_grpc.InferenceServiceStub(ch)
        obs = encode_observation(observation)
        req = inf_pb2.PredictChunkRequest(observation=obs)
        for _ in range(5):
            await stub.PredictChunk(req)
        done = 0
        end = time.perf_counter() + seconds

        async def client() -> None:
            nonlocal done
            while time.perf_counter() < end:
                await stub.PredictChunk(req)
                done += 1

        t0 = time.perf_counter()
        await asyncio.gather(*(client() for _ in range(clients)))
        return done / (time.perf_counter() - t0)


def _start_redis(tmp: Path) -> tuple[subprocess.Popen[bytes], str]:
    import redis

    port = free_port()
    (tmp / "redis").mkdir()
    proc = subprocess.Popen(
        ["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no",
         "--dir", str(tmp / "redis")],
        stdout=subprocess.DEVNULL,
    )  # fmt: skip
    client = redis.Redis(port=port, socket_connect_timeout=0.2)
    deadline = time.monotonic() + 10
    while True:
        try:
            if client.ping():
                return proc, f"redis://127.0.0.1:{port}/0"
        except redis.ConnectionError:
            if time.monotonic() > deadline:
                proc.kill()
                raise


def measure_store(
    address: str, pid: int, redis_pid: int | None, store: str, plan: Plan, generators: int,
    styles: tuple[str, ...] = ("stream", "unary", "batch"),
) -> dict[str, dict[str, Any]]:  # fmt: skip
    """CPU per decision and the largest robot count served at 30 Hz, per call style."""
    out: dict[str, dict[str, Any]] = {}
    for style in styles:
        key = f"{store}_{style}"
        load = run_load(address, plan.cpu_sessions, plan.cpu_seconds, style, server_pid=pid,
                        redis_pid=redis_pid, generators=generators)  # fmt: skip
        cpu_us = load.cpu_s / load.decisions * 1e6
        redis_us = load.redis_cpu_s / load.decisions * 1e6 if redis_pid else None
        log.info("%s: %.1f us of safeguard CPU per decision (%d robots, %d decisions)%s", key, cpu_us,
                 plan.cpu_sessions, load.decisions, f", Redis {redis_us:.1f} us" if redis_us else "")  # fmt: skip
        log.info("%s: largest robot count at 30 Hz with <= %.1f%% late", key, 100 * LATE_FRACTION)
        n, p99 = largest_served(
            lambda n, s=style: run_load(
                address, n, plan.probe_seconds, s, server_pid=pid, redis_pid=None, generators=generators
            ),
            plan,
        )
        out[key] = {"cpu_us": cpu_us, "redis_cpu_us": redis_us, "sessions": n, "p99_ms": p99}
    return out


def measure_floor(plan: Plan, generators: int) -> dict[str, Any]:
    """CPU per decision of the `benchmarks.grpc_floor` server per call style, and the robots it
    serves at 30 Hz with one stream each."""
    from benchmarks import grpc_floor

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=grpc_floor.run, args=(child,), daemon=True)
    proc.start()
    try:
        if not parent.poll(60):
            raise RuntimeError("the gRPC floor server did not start")
        address = f"127.0.0.1:{parent.recv()}"
        cpu: dict[str, float | None] = {}
        for style in ("stream", "unary", "batch"):
            load = run_load(address, plan.cpu_sessions, plan.cpu_seconds, style, server_pid=proc.pid,
                            redis_pid=None, generators=generators)  # fmt: skip
            if load.errors:
                raise RuntimeError(f"gRPC floor, {style}: {load.errors[:2]}")
            cpu[style] = _r(load.cpu_s / load.decisions * 1e6)
            log.info("grpc floor %s: %.1f us of server CPU per decision", style, cpu[style])
        log.info("grpc floor: largest robot count at 30 Hz, one stream each")
        n, _ = largest_served(
            lambda n: run_load(address, n, plan.probe_seconds, "stream", server_pid=proc.pid, redis_pid=None,
                               generators=generators),
            plan,
        )  # fmt: skip
        return {"cpu": cpu, "sessions_stream": n}
    finally:
        proc.kill()
        proc.join(timeout=10)


def _r(x: float | None, nd: int = 1) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, nd)


README_BEGIN = "<!-- services_bench:begin (generated by benchmarks/services_bench.py) -->"
README_END = "<!-- services_bench:end -->"


def readme_table(r: dict[str, Any]) -> str:
    """The README's services table, from a results/services_bench.json dict."""
    cpu, ses = r["cpu_us_per_decision"], r["sessions_30hz"]

    def mark(ok: bool) -> str:
        return "" if ok else " (**missed**)"

    rows = [
        ("step: `Evaluate` round trip, memory store, p50 / p99", f"{r['step_p50_ms']:.2f} / {r['step_p99_ms']:.2f} ms",
         "≤ 1 / ≤ 3 ms" + mark(r["step_p50_ms"] <= 1 and r["step_p99_ms"] <= 3)),
        ("step, Redis store, p99", f"{r['step_redis_p99_ms']:.2f} ms", "≤ 5 ms" + mark(r["step_redis_p99_ms"] <= 5)),
        ("tick: `Step` with inference of `pick_place/act`, p50 / p99", f"{r['tick_p50_ms']:.1f} / {r['tick_p99_ms']:.1f} ms",
         "p99 ≤ 15 ms" + mark(r["tick_p99_ms"] <= 15)),
    ]  # fmt: skip
    style_label = {
        "stream": "one stream per robot",
        "unary": "unary",
        "batch": f"`StreamEvaluateBatch`, {r.get('batch_size', BATCH)} robots per message",
    }
    cpu_targets = {"memory_stream": 100, "redis_stream": 150, "memory_batch": 100, "redis_batch": 150}
    for key in STYLES:
        if key not in cpu:  # results written before the batch call style existed
            continue
        store, style = key.split("_")
        label = f"safeguard CPU per decision, {store} store, {style_label[style]}"
        value = f"{cpu[key]:.0f} µs"
        target = cpu_targets.get(key)
        rows.append((label, value, f"≤ {target} µs{mark(cpu[key] <= target)}" if target else "—"))
    for key in STYLES:
        if key not in ses:
            continue
        store, style = key.split("_")
        label = f"robots served at 30 Hz with ≤ 0.1% of decisions > 33 ms, {store}, {style_label[style]}"
        target = "≥ 100" + mark(ses[key] >= 100) if key in ("redis_stream", "redis_batch") else "—"
        rows.append((label, str(ses[key]), target))
    floor = r.get("grpc_floor_cpu_us_per_decision")
    if floor:  # results written before the floor was measured have none
        rows.append((
            "gRPC floor: server CPU per decision with handlers that do no work, stream / unary / batch",
            " / ".join(f"{floor[k]:.0f}" for k in ("stream", "unary", "batch")) + " µs",
            "— (the lowest a Python handler can reach)",
        ))  # fmt: skip
        rows.append((
            "gRPC floor: robots served at 30 Hz, one stream each",
            str(r["grpc_floor_sessions_30hz"]["stream"]), "—",
        ))  # fmt: skip
    w = r["workers"]
    rows.append((
        "Redis stream with 1 / 2 workers: robots at 30 Hz; CPU per decision",
        f"{w['1']['sessions_30hz']} / {w['2']['sessions_30hz']}; {w['1']['cpu_us_per_decision']:.0f} / "
        f"{w['2']['cpu_us_per_decision']:.0f} µs", "—",
    ))  # fmt: skip
    rep = r["replicas"]
    rows.append((
        f"{rep['replicas']} replicas on one Redis, steps alternating: decisions equal to one core",
        f"{'yes' if rep['identical'] else '**no**'} ({rep['decisions']} decisions, {rep['mismatches']} differ)", "yes",
    ))  # fmt: skip
    rows.append(("inference throughput, 32 concurrent clients vs one at a time",
                 f"{r['inference_batching_speedup_32']:.1f}×", "≥ 3×" + mark(r["inference_batching_speedup_32"] >= 3)))  # fmt: skip
    lines = ["| metric | measured | target |", "|---|---|---|", *(f"| {a} | {b} | {c} |" for a, b, c in rows)]
    lines.append("")
    lines.append(
        f"Load average (1 min) {r['loadavg_1min_at_start']} at the start, {r['loadavg_1min_at_end']} at the end "
        f"of the run; {r['generators']} load-generator processes on the same {os.cpu_count()} cores."
    )
    return "\n".join(lines)


def update_readme(path: Path, table: str) -> bool:
    text = path.read_text()
    pattern = re.compile(re.escape(README_BEGIN) + r".*?" + re.escape(README_END), re.S)
    if not pattern.search(text):
        log.warning("%s has no services_bench markers; table not written", path)
        return False
    path.write_text(pattern.sub(lambda _m: f"{README_BEGIN}\n{table}\n{README_END}", text))
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.services_bench", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--quick", action="store_true", help="a short smoke run (small counts, 1 s probes)")
    ap.add_argument(
        "--out", type=Path, default=None, help="results JSON (default results/services_bench.json)"
    )
    ap.add_argument("--generators", type=int, default=2, help="load-generator processes (default 2)")
    ap.add_argument("--no-readme", action="store_true", help="do not regenerate the README's services table")
    ap.add_argument("--readme-from", type=Path, default=None, metavar="JSON",
                    help="only regenerate the README's services table from this results file")  # fmt: skip
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.readme_from is not None:
        return (
            0
            if update_readme(REPO / "README.md", readme_table(json.loads(args.readme_from.read_text())))
            else 1
        )
    if shutil.which("redis-server") is None:
        log.error("redis-server is required (make setup installs it)")
        return 1
    plan = Plan.quick() if args.quick else Plan()
    out = args.out or REPO / "results" / (
        "services_bench_quick.json" if args.quick else "services_bench.json"
    )
    gens = max(1, args.generators)
    tmp = Path(tempfile.mkdtemp(prefix="rewind-bench-"))
    procs: list[ServiceProcess] = []
    logs = tmp / "logs"
    logs.mkdir()
    redis_proc: subprocess.Popen[bytes] | None = None

    def stop(p: ServiceProcess) -> None:
        p.stop()
        procs.remove(p)

    try:
        load_start = os.getloadavg()[0]
        # An Evaluate-only safeguard pins the policy digest from the calibration; any digest will do.
        _, cal_alarm, db = _artifacts(tmp / "artifacts", hashlib.sha256(b"services-bench").hexdigest())
        shipped = REPO / "rewind" / "artifacts" / "pick_place" / "act"
        stage_artifacts(shipped, tmp / "artifacts", "shipped", "calibration/smoothed/pooled.json")
        base = {
            "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(tmp / "artifacts"),
            "REWIND_SAFEGUARD_LOG_LEVEL": "INFO",
        }
        redis_proc, redis_url = _start_redis(tmp)
        measured: dict[str, dict[str, Any]] = {}

        log.info("== memory store, Evaluate only")
        sg, addr = _spawn("safeguard-memory", "services.safeguard", base, logs)
        procs.append(sg)
        step_p50, step_p99 = bench_step(addr, plan.step_calls)
        measured |= measure_store(addr, sg.proc.pid, None, "memory", plan, gens)
        stop(sg)

        log.info("== Redis store, Evaluate only, 1 worker")
        rbase = {**base, "REWIND_SAFEGUARD_STATE_URL": redis_url}
        sgr, raddr = _spawn("safeguard-redis", "services.safeguard", rbase, logs)
        procs.append(sgr)
        _, step_redis_p99 = bench_step(raddr, plan.step_calls)
        measured |= measure_store(raddr, sgr.proc.pid, redis_proc.pid, "redis", plan, gens)

        stop(sgr)

        log.info("== two replicas on one Redis")
        # The check is of equality, not speed: a store reply later than the default 0.25 s (a
        # loaded machine) would make a step HOLD, a correct answer but not the reference's.
        pbase = {**rbase, "REWIND_SAFEGUARD_STORE_TIMEOUT_S": "5"}
        pair = [_spawn(f"safeguard-replica-{i}", "services.safeguard", pbase, logs) for i in range(2)]
        procs += [p for p, _ in pair]
        replicas = asyncio.run(check_replicas([a for _, a in pair], cal_alarm, db, plan, redis_url))
        log.info("replicas: %s", replicas)
        for p, _ in pair:
            stop(p)

        log.info("== Redis store, 2 workers on one port")
        sgw, waddr = _spawn("safeguard-workers", "services.safeguard", {**rbase, "REWIND_SAFEGUARD_WORKERS": "2"},
                            logs, listeners=2)  # fmt: skip
        procs.append(sgw)
        two = measure_store(waddr, sgw.proc.pid, redis_proc.pid, "redis", plan, gens, styles=("stream",))
        stop(sgw)

        log.info("== the gRPC floor: the same RPCs, handlers that do no work")
        floor = measure_floor(plan, gens)

        log.info("== Step with inference")
        inf, inf_addr = _spawn("inference", "services.inference", {
                               "REWIND_INFERENCE_POLICIES": str(shipped), "REWIND_INFERENCE_TORCH_THREADS": "1",
                               "REWIND_INFERENCE_LOG_LEVEL": "INFO"}, logs)  # fmt: skip
        procs.append(inf)
        sgi, sgi_addr = _spawn(
            "safeguard-inference",
            "services.safeguard",
            {**base, "REWIND_SAFEGUARD_INFERENCE_TARGET": inf_addr},
            logs,
        )
        procs.append(sgi)
        observations = _sim_observations(plan.tick_observations)
        tick_p50, tick_p99 = bench_tick(sgi_addr, observations, "shipped", "shipped")
        one = asyncio.run(_inference_throughput(inf_addr, 1, observations[60], plan.throughput_seconds))
        many = asyncio.run(_inference_throughput(inf_addr, 32, observations[60], plan.throughput_seconds))

        result = {
            "cpu_us_per_decision": {k: _r(measured[k]["cpu_us"]) for k in STYLES},
            "redis_server_cpu_us_per_decision": {
                k: _r(measured[k]["redis_cpu_us"]) for k in ("redis_stream", "redis_unary", "redis_batch")
            },
            "sessions_30hz": {k: measured[k]["sessions"] for k in STYLES},
            "sessions_30hz_p99_late_ms": {k: _r(measured[k]["p99_ms"], 2) for k in STYLES},
            "grpc_floor_cpu_us_per_decision": floor["cpu"],
            "grpc_floor_sessions_30hz": {"stream": floor["sessions_stream"]},
            "workers": {
                "1": {
                    "sessions_30hz": measured["redis_stream"]["sessions"],
                    "cpu_us_per_decision": _r(measured["redis_stream"]["cpu_us"]),
                },
                "2": {
                    "sessions_30hz": two["redis_stream"]["sessions"],
                    "cpu_us_per_decision": _r(two["redis_stream"]["cpu_us"]),
                },
            },
            "replicas": replicas,
            "step_p50_ms": round(step_p50, 3),
            "step_p99_ms": round(step_p99, 3),
            "step_redis_p99_ms": round(step_redis_p99, 3),
            "tick_p50_ms": round(tick_p50, 3),
            "tick_p99_ms": round(tick_p99, 3),
            "inference_batching_speedup_32": round(many / one, 2),
            "quick": args.quick,
            "generators": gens,
            "cpu_sessions": plan.cpu_sessions,
            "batch_size": BATCH,
            "notes": (
                f"{os.cpu_count()} cores; servers are separate processes on loopback, the load generator "
                f"({gens} processes) shares the machine. cpu_us_per_decision: user+system CPU of the "
                f"safeguard process tree / decisions, {plan.cpu_sessions} robots at 30 Hz for "
                f"{plan.cpu_seconds:g} s. sessions_30hz: the largest robot count (doubling, then bisecting "
                f"to {plan.probe_step}; {plan.probe_seconds:g} s per probe) with <= 0.1% of decisions later "
                "than 33 ms after the robot's tick. Call styles: unary Evaluate; one StreamEvaluate "
                f"stream per robot; StreamEvaluateBatch with each generator's robots in messages of {BATCH} "
                "(one stream per message group). Evaluate-only safeguard, synthetic K 50, D 14, d 128. "
                "tick: Step with inference of the shipped pick_place/act (one torch thread) on "
                "scripted-expert observations."
            ),
            "loadavg_1min_at_start": round(load_start, 2),
            "loadavg_1min_at_end": round(os.getloadavg()[0], 2),
        }
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        log.info("wrote %s", out)
        if not (args.quick or args.no_readme) and update_readme(REPO / "README.md", readme_table(result)):
            log.info("regenerated the services table in README.md")
        return 0
    finally:
        for p in list(procs):
            p.stop()
        if redis_proc is not None:
            redis_proc.terminate()
            redis_proc.wait(timeout=10)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
