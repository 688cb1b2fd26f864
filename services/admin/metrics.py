"""The admin's own metrics: HTTP requests and their latency, plus gauges computed per scrape."""

from __future__ import annotations

from services.common.metrics import Registry


class Metrics:
    def __init__(self) -> None:
        self._registry = Registry()
        self._requests = self._registry.counter(
            "rewind_admin_http_requests_total", "HTTP requests served by the admin."
        )
        self._latency = self._registry.histogram(
            "rewind_admin_http_request_duration_seconds", "Admin request latency."
        )

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        self._requests.inc((("route", route), ("method", method), ("status", str(status))))
        self._latency.observe(seconds, (("route", route),))

    def render(self, gauges: dict[str, tuple[str, float]]) -> str:
        """Prometheus text format; ``gauges``: name -> (help, value) computed by the caller."""
        extra: list[str] = []
        for name, (help_text, value) in gauges.items():
            extra += [f"# HELP {name} {help_text}", f"# TYPE {name} gauge", f"{name} {value}"]
        return self._registry.render(extra)
