"""What one safeguard process exports on /metrics (cumulative since start, per replica), through
prometheus_client. Observing is a bucket search and a few locked additions: cheap enough for the
30 Hz step (the per-kind counters are bound once, not looked up per step)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

from rewind.safeguard import DecisionKind
from services.common.metrics import LATENCY_BUCKETS_S
from services.safeguard.sessions import StepResult


class SafeguardMetrics:
    """Step latency (the safeguard's own time), inference latency, decisions, alarms, respawns."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.step_seconds = Histogram(
            "rewind_safeguard_step_seconds",
            "Safeguard time per step, inference excluded.",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.inference_seconds = Histogram(
            "rewind_safeguard_inference_seconds",
            "Inference round trip per Step (Evaluate: none).",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        decisions = Counter(
            "rewind_safeguard_decisions", "Decisions by kind.", ("kind",), registry=self.registry
        )
        self._decisions: dict[DecisionKind, Counter] = {
            k: decisions.labels(k.name.lower()) for k in DecisionKind if k is not DecisionKind.UNSPECIFIED
        }
        self.alarms = Counter(
            "rewind_safeguard_alarms", "Steps whose TIDE exceeded the threshold.", registry=self.registry
        )
        self.respawns = Counter("rewind_safeguard_respawns", "Respawns started.", registry=self.registry)

    def observe(self, result: StepResult) -> None:
        d = result.decision
        self.step_seconds.observe(result.safeguard_us / 1e6)
        if result.inference_ms > 0:
            self.inference_seconds.observe(result.inference_ms / 1e3)
        self._decisions[d.kind].inc()
        if d.failing:
            self.alarms.inc()
        if d.respawn is not None:
            self.respawns.inc()

    def render(self) -> str:
        return generate_latest(self.registry).decode()
