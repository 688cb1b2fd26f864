"""The repository stands alone: no tracked file cites notes that ship outside it.

Docs and code cite the paper, the vendor SDK (piper_sdk), LeRobot or a page under docs/; a
reference to a private notes file or to a directory beside the checkout is a citation no user
can follow.
"""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Spelled in pieces so this file does not match itself.
_NOTES = "FA" + "CTS"
_SHARED = "sha" + "red"
FORBIDDEN = re.compile(
    rf"\b{_NOTES}\b"  # upper case: the notes' name or a "§N" citation (not ARTIFACTS, not "facts")
    rf"|(?i:\b{_NOTES}\.md)"
    rf"|\.\./{_SHARED}\b"
    rf"|/work/{_SHARED}\b"
)


def _tracked_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True, timeout=60
    ).stdout
    return [ROOT / name for name in out.decode().split("\0") if name]


def offending_lines(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines() if FORBIDDEN.search(line)]


def test_the_pattern_catches_each_form_and_spares_artifacts():
    assert offending_lines(f"joint limits ({_NOTES} §6)")
    assert offending_lines(f"see {_NOTES.lower()}.md")
    assert offending_lines(f"read ../{_SHARED}/paper")
    assert offending_lines(f"cat /work/{_SHARED}/STYLE.md")
    assert offending_lines(f"see {_NOTES.title()}.md")
    assert not offending_lines("ARTIFACTS_ROOT = Path('rewind/artifacts'); REWIND_SAFEGUARD_ARTIFACTS_DIR")
    assert not offending_lines("training facts from its manifest")


def test_no_tracked_file_cites_notes_outside_the_repository():
    hits = []
    for path in _tracked_files():
        if not path.is_file():  # deleted in the work tree but still in the index
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # binary (images, safetensors)
        hits += [f"{path.relative_to(ROOT)}: {line}" for line in offending_lines(text)]
    assert not hits, "cite the real source (paper, vendor SDK, LeRobot, docs/) instead:\n" + "\n".join(hits)
