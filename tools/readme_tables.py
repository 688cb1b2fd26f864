"""Regenerate the README's benchmark tables from the committed results/*.json.

    .venv/bin/python tools/readme_tables.py          # rewrite the marked blocks in README.md
    .venv/bin/python tools/readme_tables.py --check  # exit 1 when README.md is out of date

A block is the text between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``; each NAME has a
renderer here that reads only ``results/NAME.json``, so every figure in the block comes from the
file the benchmark's command wrote (tests/test_readme_tables.py checks that they agree).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "results"


def _ms(v: float | None) -> str:
    if v is None:
        return "–"
    return f"{v:.2f}" if v < 10 else f"{v:.1f}"


def render_policy_bench(data: dict[str, Any]) -> str:
    meta, cases = data["meta"], data["configurations"]
    load = meta["loadavg_start"][0], meta["loadavg_end"][0]
    threads = meta["threads"]
    lines = [
        f"Inference latency (`{meta['command']}` → `results/policy_bench.json`; batch 1, "
        f"{threads['rewind']} torch threads on each side (Rewind's batch-1 calls on the count its "
        f"load-time timing chose, in brackets), median call; LeRobot {meta['lerobot'] or '–'} "
        f"(torch {meta['lerobot_torch'] or '–'}) in its own interpreter, alternating with Rewind "
        f"(torch {meta['torch']}) every two calls; 1-minute load average {load[0]:.1f} at the start and "
        f"{load[1]:.1f} at the end on {meta['cpu_count']} cores; target ratio ≤ {meta['target_ratio']}):",
        "",
        "| configuration | Rewind ms (threads) | LeRobot ms | ratio | LeRobot ms, 1 thread | ratio to LeRobot's faster | batch 8 / 32 ms (Rewind) |",
        "|---|---|---|---|---|---|---|",
    ]
    target = meta["target_ratio"]

    def ratio_cell(v: float | None) -> str:
        return "–" if v is None else f"{v:.2f}" + ("" if v <= target else " (**missed**)")

    for name, r in cases.items():
        if r["peer_measured"]:
            peer, ratio = _ms(r["lerobot_ms"]), ratio_cell(r["ratio"])
            one, best = _ms(r.get("lerobot_1thread_ms")), ratio_cell(r.get("ratio_vs_lerobot_best"))
        else:
            peer, ratio, one, best = "not measured: " + r["peer_not_measured_because"], "–", "–", "–"
        batched = f"{_ms(r['batch8_p50_ms'])} / {_ms(r['batch32_p50_ms'])}"
        threads_used = f" ({r['rewind_batch1_threads']})" if "rewind_batch1_threads" in r else ""
        lines.append(
            f"| `{name}` | {_ms(r['rewind_ms'])}{threads_used} | {peer} | {ratio} | {one} | {best} | {batched} |"
        )
    lines.append("")
    if meta["max_ratio"] is not None:
        verdict = "met" if meta["all_within_target"] else "**missed**"
        lines.append(f"Largest ratio {meta['max_ratio']:.2f}: the ≤ {target} target is {verdict}.")
        best_max = meta.get("max_ratio_vs_lerobot_best")
        if best_max is not None:
            verdict = "within" if best_max <= target else "**over**"
            lines.append(
                f"Against LeRobot's faster thread setting (it does not choose one itself), the largest "
                f"ratio is {best_max:.2f}, {verdict} the target."
            )
    else:
        lines.append(f"LeRobot was not measured in this run: {meta.get('peer_not_measured_because')}.")
    return "\n".join(lines)


RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {"policy_bench": render_policy_bench}


def regenerate(text: str, results: Path = RESULTS) -> str:
    """``text`` with every known marked block re-rendered from its results file."""
    for name, render in RENDERERS.items():
        pattern = re.compile(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)", re.DOTALL)
        if not pattern.search(text):
            raise ValueError(f"README has no <!-- {name}:begin --> ... <!-- {name}:end --> block")
        body = render(json.loads((results / f"{name}.json").read_text()))
        text = pattern.sub(lambda m, body=body: m.group(1) + body + "\n" + m.group(2), text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail when README.md differs, change nothing")
    args = parser.parse_args(argv)
    old = README.read_text()
    new = regenerate(old)
    if args.check:
        if new != old:
            print("README.md benchmark tables are out of date: run tools/readme_tables.py", file=sys.stderr)  # noqa: T201
            return 1
        return 0
    README.write_text(new)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
