"""benchmarks/policy_bench.py: a reduced run without the LeRobot peer, and with it where it is built."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PEER_PYTHON = ROOT / ".lerobot-venv" / "bin" / "python"


def _run(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / "policy_bench.json"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.policy_bench",
            "--quick",
            "--threads",
            "1",
            "--out",
            str(out),
            *args,
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=600,
    )
    return json.loads(out.read_text())


def test_reduced_run_without_peer_says_so(tmp_path: Path) -> None:
    data = _run(tmp_path, "--no-peer", "--only", "ref_state_d128_c50", "pick_place/act_fm")
    meta, cases = data["meta"], data["configurations"]
    assert meta["peer_available"] is False
    assert meta["threads"]["rewind"] == 1
    assert len(meta["loadavg_start"]) == 3
    assert set(cases) == {"ref_state_d128_c50", "pick_place/act_fm"}
    ref = cases["ref_state_d128_c50"]
    assert ref["peer_measured"] is False
    assert ref["peer_not_measured_because"] == "run with --no-peer"
    assert "lerobot_ms" not in ref
    assert "ratio" not in ref
    assert ref["rewind_ms"] > 0
    assert ref["rewind_calls"] >= 6
    assert ref["batch8_p50_ms"] > 0
    assert ref["config"]["environment_state_dim"] == 9  # LeRobot needs it; both sides read it
    assert "flow-matching" in cases["pick_place/act_fm"]["peer_not_measured_because"]
    assert meta["all_within_target"] is False  # nothing was compared


def test_missing_side_interpreter_is_reported(tmp_path: Path) -> None:
    data = _run(
        tmp_path, "--lerobot-python", str(tmp_path / "nope" / "python"), "--only", "ref_state_d128_c50"
    )
    assert data["meta"]["peer_available"] is False
    assert "no LeRobot interpreter" in data["meta"]["peer_not_measured_because"]
    case = data["configurations"]["ref_state_d128_c50"]
    assert case["peer_measured"] is False
    assert "no LeRobot interpreter" in case["peer_not_measured_because"]


def test_unknown_configuration_is_refused(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.policy_bench", "--quick", "--no-peer", "--only", "nonsense"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 2
    assert "unknown configuration" in proc.stderr


@pytest.mark.slow
@pytest.mark.skipif(
    not PEER_PYTHON.exists(), reason="the LeRobot side venv (tools/lerobot_env.sh) is not built"
)
def test_peer_measured_in_the_same_run(tmp_path: Path) -> None:
    data = _run(tmp_path, "--only", "pick_place/act")
    case = data["configurations"]["pick_place/act"]
    assert data["meta"]["lerobot"] == "0.6.1"
    assert data["meta"]["threads"] == {"rewind": 1, "lerobot": 1}
    assert case["peer_measured"] is True
    assert case["lerobot_calls"] == case["rewind_calls"]
    assert case["ratio"] == pytest.approx(case["rewind_ms"] / case["lerobot_ms"], abs=1e-3)
