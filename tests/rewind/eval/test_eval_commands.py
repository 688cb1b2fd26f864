"""Reduced-size runs of every ``rewind eval`` command on the shipped pick_place/act policy.

Tiny episode counts: they check the pipeline end to end (rollouts, thresholds, safeguarded
episodes, JSON keys, markdown, figures), not the numbers.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rewind.cli import main
from rewind.conformal import Calibration

POLICY = Path("rewind/artifacts/pick_place/act")
KEYS = {"tpr", "tnr", "balanced_accuracy", "n_success", "n_failure", "mean_detection_delay_s"}

pytestmark = pytest.mark.skipif(not (POLICY / "manifest.json").exists(), reason="shipped policy missing")


@pytest.fixture(scope="module")
def dirs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("eval")
    return root / "work", root / "results"


def _run(*argv: str) -> None:
    assert main(["eval", *argv]) == 0


def test_detection_writes_every_method(dirs: tuple[Path, Path]) -> None:
    work, out = dirs
    _run(
        "detection", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "3",
        "--calibration-episodes", "2", "--trim", "5", "--baseline-epochs", "1", "--clusters", "4",
        "--fit-source", "rollouts", "--fit-episodes", "1", "--timeout-episodes", "2",
        "--work", str(work), "--out", str(out),
    )  # fmt: skip
    doc = json.loads((out / "detection.json").read_text())
    row = doc["pick_place/act"]
    assert set(row) == {
        "rewind",
        "paper",
        "timeout",
        "tide",
        "tide_smoothed",
        "tide_episode",
        "fail_detect",
        "rnd",
        "clustering",
        "mahalanobis",
    }
    for name, r in row.items():
        # The product default's entry also names the detectors its suite held.
        assert set(r) == (KEYS | {"detectors"} if name == "rewind" else KEYS)
        assert r["n_success"] + r["n_failure"] == 3
    shipped = Calibration.load(POLICY / "calibration" / "detectors.json").detectors
    assert shipped is not None
    assert row["rewind"]["detectors"] == "+".join(shipped.names)
    assert (out / "figures" / "tide_pick_place_act.png").stat().st_size > 0
    assert "| `tide` |" in (out / "detection_pick_place_act.md").read_text()
    assert "| `rewind` |" in (out / "detection_pick_place_act.md").read_text()


def test_suite_calibration_commands(dirs: tuple[Path, Path], tmp_path: Path) -> None:
    """`rewind eval suite` and `rewind calibrate --detectors` write a detector-suite calibration
    that the session loads; the shipped file is left alone."""
    from rewind.conformal import Calibration
    from rewind.detectors import Detector
    from rewind.eval.records import RolloutSet
    from rewind.policies.spec import read_spec

    work, _ = dirs
    shipped = (POLICY / "calibration" / "detectors.json").read_bytes()
    _run(
        "suite", "--task", "pick_place", "--policy", str(POLICY), "--calibration-episodes", "2",
        "--work", str(work), "--save", str(tmp_path / "suite.json"),
    )  # fmt: skip
    cal = Calibration.load(tmp_path / "suite.json")
    assert cal.detectors is not None
    assert cal.detectors.names == ("progress", "change", "grip")  # the default suite
    assert all(e.n_scores == 2 for e in cal.detectors.entries)
    assert (POLICY / "calibration" / "detectors.json").read_bytes() == shipped
    # The scene detector, calibrated on the records' environment states in the world frame.
    _run(
        "suite", "--task", "pick_place", "--policy", str(POLICY), "--calibration-episodes", "2",
        "--detectors", "progress,change,grip,scene", "--work", str(work), "--save", str(tmp_path / "scene.json"),
    )  # fmt: skip
    scene = Calibration.load(tmp_path / "scene.json").detectors
    assert scene is not None
    assert scene.names == ("progress", "change", "grip", "scene")
    assert scene.scene_frame == "world"
    assert 0 < scene.threshold(Detector.SCENE) < 0.1  # metres: the cube carried, never teleported
    # A success run with it passes every step's scene: the cube put back near its start (the
    # paper protocol's seed 100000) is caught on the step it happens.
    _run(
        "suite", "--task", "pick_place", "--policy", str(POLICY), "--calibration-episodes", "2",
        "--detectors", "progress,scene", "--work", str(work), "--save", str(tmp_path / "scene2.json"),
    )  # fmt: skip
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "1", "--conditions", "paper",
        "--arms", "rewind", "--calibration", str(tmp_path / "scene2.json"), "--settings", "none",
        "--work", str(work), "--out", str(tmp_path / "scene_results"),
    )  # fmt: skip
    cell = json.loads((tmp_path / "scene_results" / "success.json").read_text())["pick_place/act/paper"]
    assert cell["rewind"]["detectors"] == "progress+scene"
    assert cell["rewind"]["respawns_by_detector"].get("scene", 0) >= 1
    assert cell["median_alarm_delay_s"] == 0.0
    records = RolloutSet(work, read_spec(POLICY).digest, None, "calibration").directory
    assert main([
        "calibrate", "--rollouts", str(records), "--policy", str(POLICY), "--db", str(POLICY / "recovery_db"),
        "--detectors", "progress,change,tide", "--out", str(tmp_path / "cli"),
    ]) == 0  # fmt: skip
    assert Calibration.load(tmp_path / "cli" / "detectors.json").detectors.names == (
        "progress",
        "change",
        "tide",
    )  # type: ignore[union-attr]
    with pytest.raises(SystemExit, match="needs --db"):
        main(["--debug", "calibrate", "--rollouts", str(records), "--policy", str(POLICY), "--detectors", "progress",
              "--out", str(tmp_path / "x")])  # fmt: skip


def test_success_and_ablations(dirs: tuple[Path, Path]) -> None:
    work, out = dirs
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "2",
        "--work", str(work), "--out", str(out),
    )  # fmt: skip
    doc = json.loads((out / "success.json").read_text())
    assert set(doc) == {"pick_place/act/none", "pick_place/act/perturb", "pick_place/act/paper"}
    for cond, cell in doc.items():
        assert {"baseline", "rewind", "paper_mode", "rescued", "lost", "seeds"} <= set(cell)
        assert cell["baseline"]["n"] == cell["rewind"]["n"] == cell["paper_mode"]["n"] == 2
        assert 0.0 <= cell["rewind"]["success_rate"] <= 1.0
        assert cell["rescued"] == cell["rewind"]["rescued"]
        assert cell["lost"] == cell["rewind"]["lost"]
        if not cond.endswith("/none"):
            assert "median_alarm_delay_s" in cell
            assert "perturbations" in cell
    # the paper suite alternates its two pick_place perturbations by seed
    assert doc["pick_place/act/paper"]["perturbations"] == {"reset_cube": 1, "nudge_cube": 1}
    # Re-running one arm on the same seeds keeps the other arm's result, and says so.
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "2",
        "--conditions", "none", "--arms", "rewind", "--work", str(work), "--out", str(out),
    )  # fmt: skip
    again = json.loads((out / "success.json").read_text())["pick_place/act/none"]
    assert again["paper_mode"] == doc["pick_place/act/none"]["paper_mode"]
    assert again["kept_from_earlier_run"] == ["paper_mode"]
    assert again["rewind"] == doc["pick_place/act/none"]["rewind"]  # deterministic: the same outcome
    # And the other way round: the product default kept, with the row's own counts, which are its.
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "2",
        "--conditions", "perturb", "--arms", "paper_mode", "--work", str(work), "--out", str(out),
    )  # fmt: skip
    kept = json.loads((out / "success.json").read_text())["pick_place/act/perturb"]
    assert kept["kept_from_earlier_run"] == ["rewind"]
    before = doc["pick_place/act/perturb"]
    assert (kept["rescued"], kept["lost"]) == (before["rescued"], before["lost"])
    assert kept["median_alarm_delay_s"] == before["median_alarm_delay_s"]
    # On other seeds nothing is kept: the arms would not compare on the same episodes.
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "1",
        "--conditions", "none", "--arms", "rewind", "--work", str(work), "--out", str(out),
    )  # fmt: skip
    other = json.loads((out / "success.json").read_text())["pick_place/act/none"]
    assert "paper_mode" not in other
    assert "kept_from_earlier_run" not in other
    # A model's own settings (safeguard.json; here a file given with --settings) apply to the
    # rewind arm, the scene passed from the environment state; the entry records them.
    settings = out / "settings.json"
    settings.write_text(json.dumps({
        "format": "rewind.safeguard_settings/1", "overrides": {"respawn_target": "ladder", "scene_match_m": 0.035},
        "scene_frame": "objects",
    }))  # fmt: skip
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "1", "--conditions", "paper",
        "--arms", "rewind", "--settings", str(settings), "--work", str(work), "--out", str(out),
    )  # fmt: skip
    tuned = json.loads((out / "success.json").read_text())["pick_place/act/paper"]["rewind"]
    assert tuned["model_settings"] == {
        "respawn_target": "ladder",
        "scene_match_m": 0.035,
        "scene_frame": "objects",
    }
    assert "respawn target `ladder`" in (out / "success_pick_place_act.md").read_text()
    _run(
        "success", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "1", "--conditions", "paper",
        "--arms", "rewind", "--settings", "none", "--work", str(work), "--out", str(out),
    )  # fmt: skip
    assert (
        "model_settings"
        not in json.loads((out / "success.json").read_text())["pick_place/act/paper"]["rewind"]
    )
    _run(
        "ablations", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "1",
        "--only", "peak_gap_s,respawn_target", "--work", str(work), "--out", str(out),
    )  # fmt: skip
    abl = json.loads((out / "ablations.json").read_text())["pick_place/act/perturb"]
    assert set(abl["peak_gap_s"]) == {"0.5", "1", "2"}
    assert len(abl["respawn_target"]) == 3
    assert "template" not in abl  # --only ran just these two


def test_keyframes_and_trigger_ablations(dirs: tuple[Path, Path], tmp_path: Path) -> None:
    work, out = dirs
    data, ann = tmp_path / "demos", tmp_path / "manual.json"
    assert main(["demos", "--task", "pick_place", "--episodes", "2", "--out", str(data), "--no-cameras"]) == 0
    subprocess.run(
        [sys.executable, "tools/annotate_manual_keyframes.py", "--dataset", str(data), "--out", str(ann)],
        check=True,
    )
    _run(
        "ablations", "--task", "pick_place", "--policy", str(POLICY), "--episodes", "1",
        "--only", "keyframes,trigger", "--dataset", str(data), "--annotations", str(ann),
        "--work", str(work), "--out", str(out),
    )  # fmt: skip
    abl = json.loads((out / "ablations.json").read_text())["pick_place/act/perturb"]
    assert set(abl["keyframes"]) == {"heuristic (grasped, placed)", "manual (approach, placed)"}
    (oracle,) = (v for k, v in abl["trigger"].items() if k.startswith("oracle"))
    assert oracle["n"] == 1
    # seed 100000 lifts the cube, so the knock fires and the oracle respawns
    assert oracle["episodes_with_respawn"] == 1
    md = (out / "ablations_pick_place_act_perturb.md").read_text()
    assert "| keyframes | manual (approach, placed) |" in md


def test_timing_and_report(dirs: tuple[Path, Path]) -> None:
    _, out = dirs
    _run("timing", "--policy", str(POLICY), "--steps", "50", "--repeats", "2", "--out", str(out))
    doc = json.loads((out / "timing.json").read_text())
    for case in doc["cases"].values():
        assert {"tide", "cosine_similarity", "slot_bookkeeping", "total"} <= set(case)
    _run("report", "--out", str(out))
    text = (out / "README.md").read_text()
    assert "## Detection" in text
    assert "## Task success" in text
    assert "## Timing" in text


def test_tune_recovery_tool_writes_its_comparisons(dirs: tuple[Path, Path], tmp_path: Path) -> None:
    work, _ = dirs
    out = tmp_path / "tuning.json"
    shipped = Calibration.load(Path("rewind/artifacts/pick_place/act/calibration/detectors.json")).detectors
    assert shipped is not None
    grip = "grip" in shipped.names  # a suite with the grip detector: also compared without it
    variants = [
        "default",
        "ladder",
        "per_stage",
        "retry_chunked",
        "scene_objects",
        "scene",
        "scene_objects+retry_chunked",
        *(["no_grip"] if grip else []),
    ]
    subprocess.run(
        [
            sys.executable, "tools/tune_recovery.py", "--model", "pick_place/act", "--episodes", "1",
            "--detection-episodes", "2", "--calibration-episodes", "2", "--conditions", "none",
            "--variants", ",".join(variants),
            "--work", str(work), "--out", str(out),
        ],
        check=True,
    )  # fmt: skip
    doc = json.loads(out.read_text())["pick_place/act"]
    assert doc["seeds"] == [500000, 500000]  # tuning seeds, never the evaluation's
    combos = {"change", "progress", "tide", "change+progress", "change+progress+tide"}
    if grip:
        combos |= {"grip", "change+grip+progress"}
    if "hold" in shipped.names:
        combos |= {"hold", "change+grip+hold+progress"}
    if "scene" in shipped.names:
        combos |= {"scene"}
    assert combos == set(doc["detectors"])
    # each variant records the suite it ran with; per_stage's recalibration is scored on its own
    assert doc["variants"]["none"]["retry_chunked"]["detectors"] == list(shipped.names)
    assert set(doc["variant_detection"]) == {"per_stage", "scene", *(["no_grip"] if grip else [])}
    # the scene variant: the shipped suite with the scene detector, on the records' scenes
    assert doc["variants"]["none"]["scene"]["detectors"] == [
        *[n for n in shipped.names if n != "scene"],
        "scene",
    ]
    assert doc["variant_detection"]["scene"]["thresholds"]["scene"] > 0
    assert set(doc["variants"]["none"]) == {"plain", *variants}
    # a combined variant runs with its parts' overrides together, on the shipped calibration
    both = doc["variants"]["none"]["scene_objects+retry_chunked"]
    assert both["overrides"] == {"respawn_target": "ladder", "scene_match_m": 0.035, "retry_n_execute": 25}
    assert both["detectors"] == list(shipped.names)


def test_tune_recovery_without_a_detector_table_compares_the_lift(
    dirs: tuple[Path, Path], tmp_path: Path
) -> None:
    work, _ = dirs
    out = tmp_path / "tuning_lift.json"
    subprocess.run(
        [
            sys.executable, "tools/tune_recovery.py", "--model", "pick_place/act", "--episodes", "1",
            "--detection-episodes", "0", "--conditions", "paper", "--variants", "default,lift",
            "--work", str(work), "--out", str(out),
        ],
        check=True,
    )  # fmt: skip
    doc = json.loads(out.read_text())["pick_place/act"]
    assert doc["detectors"] == {}  # no detector table asked for
    row = doc["variants"]["paper"]
    assert row["lift"]["overrides"] == {"respawn_lift_m": 0.06}
    assert row["default"]["overrides"] == {}
    assert doc["variant_detection"] == {}  # nothing recalibrated


def test_trace_respawns_prints_each_respawn_of_one_episode() -> None:
    argv = [sys.executable, "tools/trace_respawns.py", "--model", "pick_place/act", "--condition", "paper"]
    # tuning seed 500000 of the paper protocol: the plain policy fails it and the default respawns
    run = subprocess.run([*argv, "--seed", "500000", "--set", "respawn_lift_m=0.06"],
                         check=True, capture_output=True, text=True)  # fmt: skip
    lines = run.stdout.splitlines()
    assert lines[-1].split(" after ")[0] in ("success", "failure")
    respawns = [ln for ln in lines if ln.startswith("step ")]
    assert respawns
    assert all("(open " in ln or "rows" in ln for ln in respawns)
    assert any("(open " in ln for ln in respawns)  # the lift's legs, on a reachable pose
    assert any(ln.startswith("  scene at the start:") for ln in lines)
    bad = subprocess.run([*argv, "--set", "respawn_lift_m"], capture_output=True, text=True)
    assert bad.returncode != 0
    assert "expected KEY=VALUE" in bad.stderr


def test_rescue_limits_tool_measures_retries_and_the_gate(dirs: tuple[Path, Path], tmp_path: Path) -> None:
    work, _ = dirs
    out = tmp_path / "rescue_limits.json"
    for part in (
        ["retry", "--episodes", "1"],
        ["gate", "--episodes", "2", "--calibration-episodes", "2", "--widths", "4", "15"],
        ["modes", "--episodes", "2", "--n-execute", "25"],
        ["targets", "--episodes", "2", "--targets", "start", "ladder", "scene", "oracle"],
        ["oracle", "--episodes", "2"],
        ["oracle_time", "--episodes", "2"],
        ["oracle_settle", "--episodes", "2"],
        ["scene_jump", "--episodes", "2"],
        ["trace", "--episodes", "2", "--perturbation", "nudge_cube"],
    ):
        subprocess.run(
            [sys.executable, "tools/rescue_limits.py", *part, "--model", "pick_place/act",
             "--work", str(work), "--out", str(out)],
            check=True,
        )  # fmt: skip
    doc = json.loads(out.read_text())["pick_place/act"]
    assert doc["retry"]["seeds"] == [500000, 500000]  # tuning seeds, never the evaluation's
    limits = [
        doc["retry"][k]["step_limit"]
        for k in ("as_evaluated", "twice_the_limit", "twice_the_limit_redrawn_latent")
    ]
    assert limits[1] == limits[2] == 2 * limits[0]
    assert set(doc["gate"]["gate_widths"]) == {"4", "15"}
    assert doc["gate"]["calibration_episodes"] == 2
    modes = doc["modes"]
    assert modes["seeds"] == [500000, 500001]
    assert modes["ensemble_successes"] + modes["ensemble_failures"] == 2
    row = modes["chunked"]["25"]
    assert 0 <= row["failures_that_succeed"] <= modes["ensemble_failures"]
    assert row["successes_tried"] == modes["ensemble_successes"]
    # one tuning seed per paper-protocol perturbation (they alternate by seed), both targets
    per = doc["targets"]["perturbations"]
    assert {k: v["seeds"] for k, v in per.items()} == {"reset_cube": [500000], "nudge_cube": [500001]}
    assert doc["targets"]["scene_match_m"] == 0.035
    for row in per.values():
        assert set(row) == {"seeds", "plain", "start", "ladder", "scene", "oracle"}
        assert all(0 <= row[t]["success"] <= 1 for t in ("start", "ladder", "scene", "oracle"))
        assert row["oracle"]["delay_steps"] == 5
        assert row["oracle"]["succeeded"] == (row["seeds"] if row["oracle"]["success"] else [])
        assert set(row["start"]["first_targets"]) <= {"start"}
        assert row["scene"]["succeeded"] == (row["seeds"] if row["scene"]["success"] else [])
    # the oracle part: the same rows with the start pose and the oracle alone, under its own key
    oracle = doc["oracle"]["perturbations"]
    assert {k: set(v) for k, v in oracle.items()} == {k: {"seeds", "plain", "start", "oracle"} for k in per}
    assert {k: v["oracle"] for k, v in oracle.items()} == {k: v["oracle"] for k, v in per.items()}
    # the oracle with twice the step limit: the same seeds, as evaluated matching the oracle part
    timed = doc["oracle_time"]
    assert timed["step_limit"] == 300
    for k, row in timed["perturbations"].items():
        assert row["seeds"] == per[k]["seeds"]
        assert row["as_evaluated"]["success"] == per[k]["oracle"]["success"]
        assert 0 <= row["twice_the_limit"]["success"] <= len(row["seeds"])
        assert 0 <= row["plain_unperturbed"] <= len(row["seeds"])
    # the oracle with the arm settled at the start pose: the same seeds, 10 settle steps
    settled = doc["oracle_settle"]
    assert settled["settle_steps"] == 10
    assert {k: v["seeds"] for k, v in settled["perturbations"].items()} == {
        k: v["seeds"] for k, v in per.items()
    }
    # the scene's one-step moves: the successes' largest, and each fired disturbance's
    jump = doc["scene_jump"]
    assert jump["seeds"] == [500000, 500001]
    assert all(m >= 0 for m in jump["successes_largest_move_m"])
    assert len(jump["successes_largest_move_m"]) <= 2
    assert {d["perturbation"] for d in jump["disturbances"]} <= {"reset_cube", "nudge_cube"}
    assert all(d["move_m"] > 0 for d in jump["disturbances"])  # a fired disturbance moved the cube
    # the trace: the one nudge_cube seed of the two, what the detectors saw from its fire on
    tr = doc["trace"]
    assert tr["perturbation"] == "nudge_cube"
    assert set(tr["thresholds"]) == {"progress", "change", "grip", "hold"}
    (ep,) = tr["episodes"]
    assert ep["seed"] == 500001
    if ep["fired_at"] is not None:
        assert len(ep["gate_open"]) <= 15
        assert len(ep["change"]) <= 8
        assert (ep["first_alarm_steps"] is None) == (ep["first_alarm_by"] == "")
