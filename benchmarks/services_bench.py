"""Service benchmarks -> results/services_bench.json (``python -m benchmarks.services_bench``).

Every server runs as its own process (``python -m services.<name>``) on loopback; the load
generator runs in this process on the same 2-core machine, so it competes with the servers for
CPU and the numbers are pessimistic for a deployment where the robot is another machine.

- step: one ``Evaluate`` round trip (chunk + feature in, decision out), memory and Redis stores.
- tick: one ``Step`` including inference of the shipped default policy (pick_place/act, with its
  shipped checkpoint DB and smoothed calibration), fed real sim observations of the task.
  step and sessions_30hz use an Evaluate-only safeguard (no inference target) with synthetic
  artifacts (K 50, D 14, d 128), which is exactly the safeguard's own overhead.
- sessions_30hz: the largest number of concurrent sessions one safeguard serves over Evaluate at
  30 Hz each with no reply later than 33 ms, probed in steps of 10 for 3 s each.
  sessions_30hz_stream: the same with each robot on one StreamEvaluate stream (no per-call setup).
- inference_batching_speedup_32: throughput with 32 concurrent clients / one request at a time.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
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
from rewind.templates import CheckpointDB, normalize_rows
from rewind.tide import TideSettings
from services.common.channel import aio_channel, sync_channel
from services.common.convert import encode_observation
from services.common.tensors import encode_tensor

REPO = Path(__file__).resolve().parents[1]
log = logging.getLogger("services_bench")
K, D, FD = 50, 14, 128


def _percentiles(ms: list[float]) -> tuple[float, float]:
    a = np.asarray(ms)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _spawn(name: str, module: str, env: dict[str, str], log_dir: Path) -> tuple[ServiceProcess, str]:
    """Start ``python -m module`` with its log in a file (a pipe nobody reads would fill and block
    the server mid-run) and wait until its health service reports SERVING."""
    prefix = module.split(".")[-1].upper()
    port = free_port()
    proc = ServiceProcess(name, module, {**env, f"REWIND_{prefix}_PORT": str(port)}, log_dir)
    address = f"127.0.0.1:{port}"
    try:
        wait_grpc_serving(proc, address, timeout_s=120)
    except Exception:
        proc.stop()
        raise
    return proc, address


def _artifacts(root: Path, digest: str) -> None:
    cal = Calibration(
        mode=CalibrationMode.POOLED, alpha=0.01, n_scores=1000, threshold=1e9, trim=0,
        tide=TideSettings(action_scale=np.ones(D, np.float32)), chunk_size=K, policy_digest=digest,
    )  # fmt: skip
    (root / "calibrations" / "cal").mkdir(parents=True)
    (root / "calibrations" / "cal" / "calibration.json").write_text(cal.to_json() + "\n")
    rng = np.random.default_rng(0)
    db = CheckpointDB(tuple(f"slot{i}" for i in range(4)), normalize_rows(rng.normal(size=(4, FD))), digest)
    db.save(root / "checkpoint-dbs" / "db")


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


def _open(stub: sg_grpc.SafeguardServiceStub) -> str:
    req = sg_pb2.OpenSessionRequest(
        robot_id="bench", checkpoint_db="db", calibration="cal", mode=sg_pb2.SESSION_MODE_GUARD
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
    warmup = 50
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


async def _sessions_at(
    address: str, n: int, seconds: float = 3.0, stream: bool = False
) -> tuple[bool, float]:
    """n robots at 30 Hz for ``seconds``: (no reply later than 33 ms, p99 ms). ``stream``: each robot
    keeps one StreamEvaluate call open instead of a unary Evaluate per step."""
    period = 1 / 30
    async with aio_channel(address) as ch:
        stub = sg_grpc.SafeguardServiceStub(ch)
        sids = [
            (
                await stub.OpenSession(
                    sg_pb2.OpenSessionRequest(
                        robot_id=f"r{i}",
                        checkpoint_db="db",
                        calibration="cal",
                        mode=sg_pb2.SESSION_MODE_GUARD,
                    )
                )
            ).session_id
            for i in range(n)
        ]
        steps = int(seconds * 30)
        warmup = 15  # the first half second is not counted (connection and cache warm-up)
        latencies: list[float] = []
        # Built before the clock starts so that building them never stalls the event loop mid-run.
        all_reqs: list[list[Any]] = [_eval_requests(sid, steps + warmup) for sid in sids]
        if stream:
            all_reqs = [
                [sg_pb2.StreamEvaluateRequest.FromString(r.SerializeToString()) for r in rs]
                for rs in all_reqs
            ]
        t_start = time.perf_counter() + 0.1

        async def robot(i: int, reqs: list[Any]) -> None:
            start = t_start + i * period / n  # spread the robots over the period
            # No request iterator: the robot writes each step when its clock ticks.
            call = stub.StreamEvaluate() if stream else None  # type: ignore[call-arg]
            for t, r in enumerate(reqs):
                due = start + t * period
                delay = due - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)  # the 30 Hz clock of the simulated robot
                t0 = time.perf_counter()
                if call is None:
                    await stub.Evaluate(r)
                else:
                    await call.write(r)  # the same fields: StreamEvaluateRequest mirrors EvaluateRequest
                    await call.read()
                if t >= warmup:
                    latencies.append((time.perf_counter() - t0) * 1000)
            if call is not None:
                await call.done_writing()

        await asyncio.gather(*(robot(i, r) for i, r in enumerate(all_reqs)))
        for s in sids:
            await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=s))
    worst = max(latencies)
    return worst <= 33.0, float(np.percentile(latencies, 99))


def bench_sessions(address: str, stream: bool = False) -> tuple[int, float]:
    best, best_p99 = 0, float("nan")
    for n in range(10, 1001, 10):
        ok, p99 = asyncio.run(_sessions_at(address, n, stream=stream))
        log.info("%d sessions at 30 Hz over %s: %s (p99 %.2f ms)", n, "StreamEvaluate" if stream else "Evaluate",
                 "ok" if ok else "missed", p99)  # fmt: skip
        if not ok:
            break
        best, best_p99 = n, p99
    return best, best_p99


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


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if shutil.which("redis-server") is None:
        log.error("redis-server is required (make setup installs it)")
        return 1
    tmp = Path(tempfile.mkdtemp(prefix="rewind-bench-"))
    procs: list[ServiceProcess] = []
    logs = tmp / "logs"
    logs.mkdir()
    try:
        load_start = os.getloadavg()[0]
        # An Evaluate-only safeguard pins the policy digest from the calibration; any digest will do.
        _artifacts(tmp / "artifacts", hashlib.sha256(b"services-bench").hexdigest())
        shipped = REPO / "rewind" / "artifacts" / "pick_place" / "act"
        stage_artifacts(shipped, tmp / "artifacts", "shipped", "calibration/smoothed/pooled.json")
        base = {"REWIND_SAFEGUARD_ARTIFACTS_DIR": str(tmp / "artifacts"),
                "REWIND_SAFEGUARD_LOG_LEVEL": "INFO"}  # fmt: skip
        sg, sg_addr = _spawn(
            "safeguard", "services.safeguard", base, logs
        )  # Evaluate only: the safeguard's own cost
        procs.append(sg)
        step_p50, step_p99 = bench_step(sg_addr)
        sessions, sessions_p99 = bench_sessions(sg_addr)
        stream_sessions, stream_p99 = bench_sessions(sg_addr, stream=True)
        sg.stop()
        procs.remove(sg)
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
        observations = _sim_observations(650)
        tick_p50, tick_p99 = bench_tick(sgi_addr, observations, "shipped", "shipped")
        one = asyncio.run(_inference_throughput(inf_addr, 1, observations[60]))
        many = asyncio.run(_inference_throughput(inf_addr, 32, observations[60]))
        port = str(free_port())
        (tmp / "redis").mkdir()
        redis_proc = subprocess.Popen(
            [
                "redis-server",
                "--port",
                port,
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--dir",
                str(tmp / "redis"),
            ],
            stdout=subprocess.DEVNULL,
        )
        try:
            _wait_redis(int(port))
            sgr, sgr_addr = _spawn(
                "safeguard-redis", "services.safeguard",
                {**base, "REWIND_SAFEGUARD_STATE_URL": f"redis://127.0.0.1:{port}/0"}, logs,
            )  # fmt: skip
            procs.append(sgr)
            _, step_redis_p99 = bench_step(sgr_addr)
        finally:
            redis_proc.terminate()
            redis_proc.wait(timeout=10)
        log.info("step %.3f/%.3f ms, redis p99 %.3f ms, tick %.2f/%.2f ms, batching %.1f/s -> %.1f/s",
                 step_p50, step_p99, step_redis_p99, tick_p50, tick_p99, one, many)  # fmt: skip
        result = {
            "step_p50_ms": round(step_p50, 3),
            "step_p99_ms": round(step_p99, 3),
            "step_redis_p99_ms": round(step_redis_p99, 3),
            "tick_p50_ms": round(tick_p50, 3),
            "tick_p99_ms": round(tick_p99, 3),
            "sessions_30hz": sessions,
            "sessions_30hz_p99_ms": round(sessions_p99, 3) if sessions else None,
            "sessions_30hz_stream": stream_sessions,
            "sessions_30hz_stream_p99_ms": round(stream_p99, 3) if stream_sessions else None,
            "inference_batching_speedup_32": round(many / one, 2),
            "notes": (
                "2-core machine; servers are separate processes, the load generator (one asyncio "
                "process) shares the machine. step/sessions: Evaluate-only safeguard (sessions_30hz_stream: "
                "one StreamEvaluate stream per robot), synthetic K 50, "
                "D 14, d 128. tick: Step with inference of the shipped pick_place/act (one torch "
                "thread) on scripted-expert observations."
            ),
            "loadavg_1min_at_start": round(load_start, 2),
            "loadavg_1min_at_end": round(os.getloadavg()[0], 2),
        }
        out = REPO / "results" / "services_bench.json"
        out.parent.mkdir(exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        log.info("wrote %s", out)
        return 0
    finally:
        for p in procs:
            p.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def _wait_redis(port: int) -> None:
    import redis

    client = redis.Redis(port=port, socket_connect_timeout=0.2)
    deadline = time.monotonic() + 10
    while True:
        try:
            if client.ping():
                return
        except redis.ConnectionError:
            if time.monotonic() > deadline:
                raise


if __name__ == "__main__":
    sys.exit(main())
