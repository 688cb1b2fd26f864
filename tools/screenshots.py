"""Screenshots of the admin's operator view for the README, from a real run.

    .venv/bin/python tools/screenshots.py [--out docs/images]

Starts Redis, inference, safeguard and admin (tools/viewstack.py), publishes the shipped
pick_place/act detector-suite calibration and recovery DB to the admin, runs one sim episode with
the cube knocked off (seed 7004, as in `rewind demo`), and has headless Chromium save:

    admin_live.png         the live view while the episode runs, after the respawn
    admin_episode.png      the episode's page in the history once it closed
    admin_calibration.png  the page of a detector suite calibrated here (`rewind rollout` of
                           --calib-episodes successful episodes, then `rewind calibrate
                           --detectors progress,change`): the shipped calibration files predate
                           stored scores, so their page has no histogram to show
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from viewstack import NAME, POLICY, get_json, headless_chromium, start_stack

from rewind.conformal import Calibration


def wait(what: str, predicate, timeout_s: float = 300.0, every_s: float = 0.25):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every_s)
    raise TimeoutError(f"timed out waiting for {what}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("docs/images"))
    p.add_argument("--calib-episodes", type=int, default=40)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with ExitStack() as exits, tempfile.TemporaryDirectory(prefix="rewind-shots-") as tmp:
        root = Path(tmp)
        rewind = [sys.executable, "-m", "rewind.cli"]
        subprocess.run(
            [*rewind, "rollout", "--task", "pick_place", "--policy", str(POLICY), "--episodes",
             str(args.calib_episodes), "--threads", "1", "--seed-start", "300000", "--out", str(root / "calib")],
            check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        subprocess.run(
            [*rewind, "calibrate", "--rollouts", str(root / "calib"), "--policy", str(POLICY), "--detectors",
             "progress,change", "--db", str(POLICY / "recovery_db"), "--alpha-total", "0.05", "--out", str(root / "fresh")],
            check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        stack = start_stack(root, exits)
        cal = Calibration.load(POLICY / "calibration" / "detectors.json")
        calpath = root / "calibration.json"
        cal.save(calpath)
        stack.upload("calibrations", NAME, {"calibration.json": calpath})
        stack.upload("calibrations", f"{NAME}-fresh", {"calibration.json": root / "fresh" / "detectors.json"})
        db = POLICY / "recovery_db"
        stack.upload(
            "checkpoint-dbs",
            NAME,
            {f: db / f for f in ("checkpoint_db.json", "checkpoint_db.safetensors")},
        )
        driver = headless_chromium(exits, width=1200, height=1150)
        client = stack.run_client(root / "run")
        driver.get(stack.admin_url + "/")

        def live_respawned() -> bool:
            rows = get_json(stack.admin_url + "/v1/sessions")["sessions"]  # type: ignore[index]
            return bool(rows) and rows[0]["summary"]["respawns"] >= 1

        wait("a respawn", live_respawned)
        time.sleep(4.0)  # let the trajectory and a few seconds after it show in the picture
        driver.find_element("id", "tide-plot")
        driver.save_screenshot(str(args.out / "admin_live.png"))
        client.wait(timeout=600)
        sid = wait(
            "the episode in the history",
            lambda: (get_json(stack.admin_url + "/v1/sessions/history")["sessions"] or [None])[0],  # type: ignore[index]
        )["session_id"]
        driver.get(f"{stack.admin_url}/history/{sid}")
        wait("the episode page", lambda: driver.find_elements("css selector", "#events tr"))
        driver.save_screenshot(str(args.out / "admin_episode.png"))
        driver.get(f"{stack.admin_url}/artifacts/calibrations/{NAME}-fresh/production")
        wait(
            "the calibration page", lambda: driver.find_elements("css selector", "svg.histogram path.series")
        )
        driver.save_screenshot(str(args.out / "admin_calibration.png"))
    sys.stdout.write(f"wrote {args.out}/admin_live.png, admin_episode.png, admin_calibration.png\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
