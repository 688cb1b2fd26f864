"""The admin's own metrics through prometheus_client: HTTP requests and their latency, plus
gauges computed per scrape (jobs, live sessions, the history)."""

from __future__ import annotations

import threading
from collections.abc import Iterator

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from services.common.metrics import LATENCY_BUCKETS_S

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class _ScrapeGauges(Collector):
    """Gauges whose values the caller computes for the scrape in progress."""

    def __init__(self) -> None:
        self.values: dict[str, tuple[str, float]] = {}

    def collect(self) -> Iterator[Metric]:
        for name, (help_text, value) in self.values.items():
            yield GaugeMetricFamily(name, help_text, value=value)


class Metrics:
    def __init__(self) -> None:
        self._registry = CollectorRegistry(auto_describe=False)
        self._requests = Counter(
            "rewind_admin_http_requests",
            "HTTP requests served by the admin.",
            ("route", "method", "status"),
            registry=self._registry,
        )
        self._latency = Histogram(
            "rewind_admin_http_request_duration_seconds",
            "Admin request latency.",
            ("route",),
            buckets=LATENCY_BUCKETS_S,
            registry=self._registry,
        )
        self._gauges = _ScrapeGauges()
        self._registry.register(self._gauges)
        self._lock = threading.Lock()

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        self._requests.labels(route, method, str(status)).inc()
        self._latency.labels(route).observe(seconds)

    def render(self, gauges: dict[str, tuple[str, float]]) -> str:
        """Prometheus text format; ``gauges``: name -> (help, value) computed by the caller."""
        with self._lock:  # one scrape's gauges at a time
            self._gauges.values = gauges
            try:
                return generate_latest(self._registry).decode()
            finally:
                self._gauges.values = {}
