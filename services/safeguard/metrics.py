"""What one safeguard process exports on /metrics (cumulative since start, per replica)."""

from __future__ import annotations

from rewind.safeguard import DecisionKind
from services.common.metrics import Labels, Registry
from services.safeguard.sessions import StepResult

_KIND_LABELS: dict[DecisionKind, Labels] = {
    k: (("kind", k.name.lower()),) for k in DecisionKind if k is not DecisionKind.UNSPECIFIED
}


class SafeguardMetrics:
    """Step latency (the safeguard's own time), inference latency, decisions, alarms, respawns."""

    def __init__(self) -> None:
        self.registry = Registry()
        self.step_seconds = self.registry.histogram(
            "rewind_safeguard_step_seconds", "Safeguard time per step, inference excluded."
        )
        self.inference_seconds = self.registry.histogram(
            "rewind_safeguard_inference_seconds", "Inference round trip per Step (Evaluate: none)."
        )
        self.decisions = self.registry.counter("rewind_safeguard_decisions_total", "Decisions by kind.")
        self.alarms = self.registry.counter(
            "rewind_safeguard_alarms_total", "Steps whose TIDE exceeded the threshold."
        )
        self.respawns = self.registry.counter("rewind_safeguard_respawns_total", "Respawns started.")

    def observe(self, result: StepResult) -> None:
        d = result.decision
        self.step_seconds.observe(result.safeguard_us / 1e6)
        if result.inference_ms > 0:
            self.inference_seconds.observe(result.inference_ms / 1e3)
        self.decisions.inc(_KIND_LABELS[d.kind])
        if d.failing:
            self.alarms.inc()
        if d.respawn is not None:
            self.respawns.inc()

    def render(self) -> str:
        return self.registry.render()
