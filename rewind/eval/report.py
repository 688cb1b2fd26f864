"""Plots and markdown for sim-client runs: TIDE traces with the threshold and alarms, per-slot
similarity curves, and the with/without Rewind-IL comparison table.

Reads what ``python -m clients.sim --out DIR`` writes: ``summary.json`` and, per episode,
``episode_<seed>.npz`` (kinds, tide, threshold, failing, similarities, tick_ms, phases) beside its
JSON summary. matplotlib only (Agg backend); no network, no torch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

KIND_RESPAWN = 2
KIND_HOLD = 3


@dataclass(frozen=True, slots=True)
class RunSummary:
    """Aggregate of one sim-client run (one arm of the comparison)."""

    label: str
    episodes: int
    successes: int
    alarms: int
    respawns: int
    holds: int
    tick_p50_ms: float
    tick_p99_ms: float

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")


def _episode_files(run_dir: Path) -> list[Path]:
    return sorted(run_dir.glob("episode_*.npz"))


def summarize_run(run_dir: Path, label: str) -> RunSummary:
    summary = json.loads((run_dir / "summary.json").read_text())
    eps = summary["episodes"]
    ticks = np.concatenate(
        [np.load(f, allow_pickle=False)["tick_ms"] for f in _episode_files(run_dir)] or [np.zeros(0)]
    )
    ticks = ticks[np.isfinite(ticks)]
    return RunSummary(
        label=label,
        episodes=len(eps),
        successes=sum(1 for e in eps if e["success"]),
        alarms=sum(int(e["alarms"]) for e in eps),
        respawns=sum(int(e["respawns"]) for e in eps),
        holds=sum(int(e["holds"]) for e in eps),
        tick_p50_ms=float(np.percentile(ticks, 50)) if ticks.size else float("nan"),
        tick_p99_ms=float(np.percentile(ticks, 99)) if ticks.size else float("nan"),
    )


def _pick_episode(run_dir: Path) -> Path | None:
    """The most telling episode: one that respawned, else one that alarmed, else the first."""
    files = _episode_files(run_dir)
    for f in files:
        if (np.load(f, allow_pickle=False)["kinds"] == KIND_RESPAWN).any():
            return f
    for f in files:
        if np.load(f, allow_pickle=False)["failing"].any():
            return f
    return files[0] if files else None


def plot_episode(npz: Path, out_png: Path, *, title: str, slot_names: tuple[str, ...] = ()) -> None:
    """Three panels: TIDE with its threshold; the progress clock and the change score with the
    steps each detector fired; per-slot cosine similarity. Respawn trajectories are shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = np.load(npz, allow_pickle=False)
    tide: npt.NDArray[np.float64] = rec["tide"]
    thr: npt.NDArray[np.float64] = rec["threshold"]
    t = np.arange(tide.size) / 30.0
    has_det = "progress_s" in rec.files
    fig, axes = plt.subplots(3 if has_det else 2, 1, figsize=(9, 7.5 if has_det else 5.5), sharex=True,
                             constrained_layout=True)  # fmt: skip
    ax1, ax_sim = axes[0], axes[-1]
    ax1.semilogy(t, np.where(tide > 0, tide, np.nan), lw=1.2, label="TIDE")
    ax1.plot(t, thr, "k--", lw=1, label="TIDE threshold")
    bits = rec["detector_bits"] if has_det else np.zeros(tide.size, np.int8)
    alarm = rec["failing"].astype(bool) & ((bits == 0) | ((bits & 4) > 0))
    ax1.plot(t[alarm], tide[alarm], "rx", ms=6, label="TIDE alarm")
    respawn = rec["kinds"] == KIND_RESPAWN
    for ax in axes:
        for x in t[respawn]:
            ax.axvspan(x, x + 1 / 30, color="orange", alpha=0.25, lw=0)
    ax1.set_ylabel("TIDE (normalized units²)")
    ax1.set_title(title)
    ax1.legend(loc="upper left", fontsize=8)
    if has_det:
        ax2 = axes[1]
        ax2.plot(t, rec["progress_s"], lw=1.2, label="progress clock (s)")
        ax2.set_ylabel("s since slot progress")
        axc = ax2.twinx()
        axc.semilogy(
            t, np.where(rec["change"] > 0, rec["change"], np.nan), lw=1, c="tab:green", label="change"
        )
        axc.set_ylabel("change 1 - cos")
        for bit, name, c in ((1, "change", "tab:green"), (2, "progress", "tab:blue")):
            fired = (bits & bit) > 0
            ax2.plot(t[fired], rec["progress_s"][fired], "v", c=c, ms=7, label=f"{name} alarm")
        ax2.legend(loc="upper left", fontsize=8)
    sims = rec["similarities"]
    for k in range(sims.shape[1] if sims.ndim == 2 else 0):
        name = slot_names[k] if k < len(slot_names) else f"slot {k}"
        ax_sim.plot(t, sims[:, k], lw=1.2, label=name)
    ax_sim.set_ylabel("cosine similarity")
    ax_sim.set_xlabel("time (s); shaded: respawn trajectory")
    if sims.ndim == 2 and sims.shape[1]:
        ax_sim.legend(loc="lower right", fontsize=8)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def write_demo_report(
    runs: list[tuple[str, Path]], out_dir: Path, *, slot_names: tuple[str, ...] = ()
) -> tuple[list[RunSummary], Path]:
    """Markdown report with the comparison table and one annotated trace per run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = [summarize_run(d, label) for label, d in runs]
    lines = [
        "# Rewind demo report",
        "",
        "| run | success | alarms | respawns | holds | tick p50 (ms) | tick p99 (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        lines.append(
            f"| {s.label} | {s.successes}/{s.episodes} ({100 * s.success_rate:.0f}%) | {s.alarms} | "
            f"{s.respawns} | {s.holds} | {s.tick_p50_ms:.2f} | {s.tick_p99_ms:.2f} |"
        )
    lines.append("")
    for (label, d), s in zip(runs, summaries, strict=True):
        ep = _pick_episode(d)
        if ep is None:
            continue
        png = out_dir / f"trace_{s.label.replace(' ', '_').replace('/', '_')}.png"
        plot_episode(ep, png, title=f"{label}: {ep.stem}", slot_names=slot_names)
        lines += [f"## {label}", "", f"![{label}]({png.name})", ""]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    return summaries, report
