"""End to end: real inference and safeguard processes, the real sim client, the shipped model.

A knocked-off cube (the pick_place perturbation) must be detected by TIDE and answered with a
respawn, after the perturbation fired; and the monitor-only session must never respawn.
"""

import json
import os
import subprocess
import sys
from contextlib import ExitStack

import numpy as np
import pytest

from rewind.commands.localstack import (
    ARTIFACTS,
    ServiceProcess,
    free_port,
    stage_artifacts,
    wait_grpc_serving,
)
from rewind.eval.report import write_demo_report

POLICY = ARTIFACTS / "pick_place" / "act"
# A seed whose knocked cube the shipped policy does not recover from on its own (checked below
# through the monitor run); the smoothed calibration flags it with a clear margin.
SEED = 7004
TOKEN = "e2e-token"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    root = tmp_path_factory.mktemp("stack")
    (root / "logs").mkdir()
    stage_artifacts(POLICY, root / "artifacts", "pp", "calibration/smoothed/pooled.json")
    inf_port, sg_port = free_port(), free_port()
    with ExitStack() as stack:
        inf = ServiceProcess(
            "inference",
            "services.inference",
            {
                "REWIND_INFERENCE_PORT": str(inf_port),
                "REWIND_INFERENCE_POLICIES": str(POLICY),
                "REWIND_INFERENCE_TORCH_THREADS": "1",
                "REWIND_INFERENCE_AUTH_TOKEN": TOKEN,
            },
            root / "logs",
        )
        stack.callback(inf.stop)
        sg = ServiceProcess(
            "safeguard",
            "services.safeguard",
            {
                "REWIND_SAFEGUARD_PORT": str(sg_port),
                "REWIND_SAFEGUARD_INFERENCE_TARGET": f"127.0.0.1:{inf_port}",
                "REWIND_SAFEGUARD_INFERENCE_TOKEN": TOKEN,
                "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(root / "artifacts"),
                "REWIND_SAFEGUARD_AUTH_TOKEN": TOKEN,
            },
            root / "logs",
        )
        stack.callback(sg.stop)
        wait_grpc_serving(inf, f"127.0.0.1:{inf_port}", 120)
        wait_grpc_serving(sg, f"127.0.0.1:{sg_port}", 60)
        yield root, f"127.0.0.1:{sg_port}"


def _run_client(address, out, *extra):
    cmd = [
        sys.executable, "-m", "clients.sim", "--safeguard", address, "--task", "pick_place",
        "--episodes", "1", "--seed", str(SEED), "--perturbation", "knock_cube",
        "--checkpoint-db", "pp", "--calibration", "pp", "--as-fast-as-possible", "--quiet",
        "--deadline-ms", "500", "--out", str(out), *extra,
    ]  # fmt: skip
    subprocess.run(cmd, env={**os.environ, "REWIND_TOKEN": TOKEN}, check=True, timeout=300)
    return json.loads((out / "summary.json").read_text())["episodes"][0]


def test_perturbation_is_detected_and_the_arm_respawns(stack):
    root, address = stack
    guard = _run_client(address, root / "guard")
    assert guard["perturbed_at_step"] is not None
    assert guard["alarms"] >= 1
    assert guard["respawns"] >= 1
    assert guard["respawn_steps"][0] > guard["perturbed_at_step"]
    assert guard["link_failures"] == 0

    monitor = _run_client(address, root / "monitor", "--monitor")
    assert monitor["respawns"] == 0
    assert monitor["alarms"] >= 1
    # Alarms count the onsets of flagged stretches, not the flagged steps.
    failing = np.load(root / "monitor" / f"episode_{SEED:06d}.npz", allow_pickle=False)["failing"]
    onsets = int(failing[0]) + int(np.count_nonzero(failing[1:] & ~failing[:-1]))
    assert monitor["alarms"] == onsets
    assert not monitor["success"]  # the policy alone does not recover from this knock

    summaries, report = write_demo_report(
        [("Rewind-IL", root / "guard"), ("monitor", root / "monitor")], root / "report"
    )
    assert [s.respawns for s in summaries] == [guard["respawns"], 0]
    assert report.is_file()
    assert sorted(p.name for p in (root / "report").glob("*.png")) == [
        "trace_Rewind-IL.png",
        "trace_monitor.png",
    ]
