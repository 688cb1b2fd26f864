"""A reduced run of benchmarks/services_bench.py (``--quick``): every process it starts, the
load generators, the two-replica check and the results keys the README and the acceptance read.
No timing is asserted: the machine may be loaded; the numbers only have to be there."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
STYLES = {"memory_stream", "redis_stream", "memory_unary", "redis_unary", "memory_batch", "redis_batch"}


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quick_services_bench_writes_every_key(tmp_path):
    out = tmp_path / "services_bench.json"
    readme = (REPO / "README.md").read_text()
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.services_bench", "--quick", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=880,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads(out.read_text())
    assert set(r["cpu_us_per_decision"]) == STYLES
    assert all(v is not None and v > 0 for v in r["cpu_us_per_decision"].values())
    assert set(r["sessions_30hz"]) == STYLES
    assert all(isinstance(v, int) and v >= 0 for v in r["sessions_30hz"].values())
    # the transport's own cost, measured with the same load: handlers that do no work
    assert set(r["grpc_floor_cpu_us_per_decision"]) == {"stream", "unary", "batch"}
    assert all(v is not None and v > 0 for v in r["grpc_floor_cpu_us_per_decision"].values())
    assert isinstance(r["grpc_floor_sessions_30hz"]["stream"], int)
    assert set(r["workers"]) == {"1", "2"}
    assert r["workers"]["2"]["cpu_us_per_decision"] > 0
    rep = r["replicas"]
    assert rep["identical"] is True, rep
    assert rep["mismatches"] == 0
    assert rep["trace_complete"] is True
    assert rep["respawns_per_robot"] > 0  # the check covers a respawn, not only plain steps
    for key in ("step_p50_ms", "step_p99_ms", "step_redis_p99_ms", "tick_p50_ms", "tick_p99_ms"):
        assert math.isfinite(r[key])
        assert r[key] > 0
    assert r["quick"] is True
    assert "loadavg_1min_at_start" in r
    assert (REPO / "README.md").read_text() == readme  # --quick leaves the README alone


def test_readme_table_is_generated_from_the_results(tmp_path):
    sys.path.insert(0, str(REPO))
    from benchmarks.services_bench import README_BEGIN, README_END, readme_table, update_readme

    r = {
        "cpu_us_per_decision": {"memory_stream": 90.0, "redis_stream": 160.0, "memory_unary": 200.0, "redis_unary": 260.0},
        "sessions_30hz": {"memory_stream": 180, "redis_stream": 90, "memory_unary": 80, "redis_unary": 60},
        "workers": {"1": {"sessions_30hz": 90, "cpu_us_per_decision": 160.0},
                    "2": {"sessions_30hz": 150, "cpu_us_per_decision": 170.0}},
        "replicas": {"replicas": 2, "identical": True, "decisions": 360, "mismatches": 0},
        "step_p50_ms": 0.8, "step_p99_ms": 1.2, "step_redis_p99_ms": 2.0, "tick_p50_ms": 6.0,
        "tick_p99_ms": 8.0, "inference_batching_speedup_32": 5.0, "loadavg_1min_at_start": 1.0,
        "loadavg_1min_at_end": 1.5, "generators": 2,
    }  # fmt: skip
    table = readme_table(r)
    assert (
        "| safeguard CPU per decision, redis store, one stream per robot | 160 µs | ≤ 150 µs (**missed**) |"
        in table
    )
    assert "| safeguard CPU per decision, memory store, one stream per robot | 90 µs | ≤ 100 µs |" in table
    assert "redis, one stream per robot | 90 | ≥ 100 (**missed**) |" in table
    assert "decisions equal to one core | yes (360 decisions, 0 differ) |" in table
    assert "batch" not in table  # results written before the batch call style: no such rows
    assert "gRPC floor" not in table  # nor before the floor was measured
    r["cpu_us_per_decision"] |= {"memory_batch": 95.0, "redis_batch": 151.0}
    r["sessions_30hz"] |= {"memory_batch": 300, "redis_batch": 120}
    r["batch_size"] = 32
    table = readme_table(r)
    assert (
        "| safeguard CPU per decision, memory store, `StreamEvaluateBatch`, 32 robots per message | 95 µs | ≤ 100 µs |"
        in table
    )
    assert (
        "redis store, `StreamEvaluateBatch`, 32 robots per message | 151 µs | ≤ 150 µs (**missed**) |"
        in table
    )
    assert "redis, `StreamEvaluateBatch`, 32 robots per message | 120 | ≥ 100 |" in table
    r["grpc_floor_cpu_us_per_decision"] = {"stream": 240.0, "unary": 410.0, "batch": 9.0}
    r["grpc_floor_sessions_30hz"] = {"stream": 150}
    table = readme_table(r)
    assert "work, stream / unary / batch | 240 / 410 / 9 µs |" in table
    assert "| gRPC floor: robots served at 30 Hz, one stream each | 150 | — |" in table
    page = tmp_path / "README.md"
    page.write_text(f"before\n{README_BEGIN}\nold table\n{README_END}\nafter\n")
    assert update_readme(page, table)
    text = page.read_text()
    assert "old table" not in text
    assert text.startswith(f"before\n{README_BEGIN}\n| metric |")
    assert text.endswith(f"{README_END}\nafter\n")
