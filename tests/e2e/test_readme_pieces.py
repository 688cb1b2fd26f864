"""The README's "Running the pieces yourself" block, run by bash as written.

Only two things change, both textual and listed in SUBSTITUTIONS: the fixed ports become free
ones (tests never bind fixed ports) and the episode counts shrink (40 rollouts and 50
demonstrations would take an hour on two cores). Every other word, path and flag is the
README's: the layout `calibrate` / `build-db` write is what the safeguard's artifacts directory
and `rewind push` take, and the pushed versions are what a safeguard behind the admin serves.
"""

from __future__ import annotations

import json
import os
import sys
import urllib.request
from contextlib import ExitStack
from pathlib import Path

import pytest
from doc_blocks import bash_block, run_block, substitute

from rewind.commands.localstack import free_port
from services.common.artifacts import ArtifactKind, artifact_digest

REPO = Path(__file__).resolve().parents[2]
TOKEN = "readme-token"


@pytest.mark.slow
def test_the_readme_pieces_run_as_written(tmp_path: Path) -> None:
    ports = {p: str(free_port()) for p in ("50051", "50052", "50053", "8000")}
    substitutions = {
        **{f"{p}": q for p, q in ports.items()},
        "--episodes 40": "--episodes 3",
        "--episodes 50": "--episodes 3",
        # 3 episodes give about 200 TIDE scores: alpha 0.001 needs about 1000 for a finite threshold.
        "--alpha 0.001 --ema 0.98": "--alpha 0.01 --ema 0.98",
    }
    commands = bash_block(REPO / "README.md", "## Running the pieces yourself")
    assert len(commands) == 12, commands
    # The working directory holds what the README's relative paths name: the shipped model.
    (tmp_path / "rewind").symlink_to(REPO / "rewind")
    venv_bin = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{venv_bin}:{os.environ['PATH']}", "REWIND_TOKEN": TOKEN}
    env.pop("REWIND_SAFEGUARD_TARGET", None)

    with ExitStack() as stack:
        run_block(commands, tmp_path, env, stack, lambda c: substitute(c, substitutions))

        art = tmp_path / "artifacts"
        cal = {"calibration.json": (art / "calibrations" / "pick_place" / "calibration.json").read_bytes()}
        db_dir = art / "checkpoint-dbs" / "pick_place"
        db = {f: (db_dir / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files}
        admin = f"http://127.0.0.1:{ports['8000']}"
        for kind, files in ((ArtifactKind.CALIBRATION, cal), (ArtifactKind.CHECKPOINT_DB, db)):
            with urllib.request.urlopen(f"{admin}/v1/{kind.value}/pick_place/versions/production") as r:
                assert json.load(r)["version"] == artifact_digest(files)
