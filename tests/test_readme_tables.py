"""The README's benchmark tables are what tools/readme_tables.py renders from results/*.json."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "tools" / "readme_tables.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_tables_are_up_to_date() -> None:
    tool = _tool()
    text = (ROOT / "README.md").read_text()
    assert tool.regenerate(text) == text, "run tools/readme_tables.py after a benchmark"


def test_policy_table_shows_every_configuration_and_the_peer_state() -> None:
    tool = _tool()
    data = json.loads((ROOT / "results" / "policy_bench.json").read_text())
    table = tool.render_policy_bench(data)
    for name, case in data["configurations"].items():
        row = next(line for line in table.splitlines() if line.startswith(f"| `{name}` |"))
        if case["peer_measured"]:
            assert f"{case['ratio']:.2f}" in row
        else:
            assert "not measured" in row


def test_missing_block_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="policy_bench:begin"):
        _tool().regenerate("# a README without the markers\n")
