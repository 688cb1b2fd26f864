"""A tiny Prometheus text exposition: counters and fixed-bucket histograms (no client library)."""

from __future__ import annotations

import threading
from collections import defaultdict

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


def _labels(labels: tuple[tuple[str, str], ...]) -> str:
    if not labels:
        return ""
    inner = ",".join(
        f'{k}="{v.replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"' for k, v in labels
    )
    return "{" + inner + "}"


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requests: defaultdict[tuple[tuple[str, str], ...], int] = defaultdict(int)
        self._hist: defaultdict[tuple[tuple[str, str], ...], list[float]] = defaultdict(
            lambda: [0.0] * (len(LATENCY_BUCKETS_S) + 2)  # buckets..., +Inf count, sum
        )

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        with self._lock:
            self._requests[(("route", route), ("method", method), ("status", str(status)))] += 1
            h = self._hist[(("route", route),)]
            for i, b in enumerate(LATENCY_BUCKETS_S):
                if seconds <= b:
                    h[i] += 1
            h[-2] += 1
            h[-1] += seconds

    def render(self, gauges: dict[str, tuple[str, float]]) -> str:
        """Prometheus text format; ``gauges``: name -> (help, value) computed by the caller."""
        out = [
            "# HELP rewind_admin_http_requests_total HTTP requests served by the admin.",
            "# TYPE rewind_admin_http_requests_total counter",
        ]
        with self._lock:
            out += [
                f"rewind_admin_http_requests_total{_labels(k)} {v}" for k, v in sorted(self._requests.items())
            ]
            out += [
                "# HELP rewind_admin_http_request_duration_seconds Admin request latency.",
                "# TYPE rewind_admin_http_request_duration_seconds histogram",
            ]
            for k, h in sorted(self._hist.items()):
                for i, b in enumerate(LATENCY_BUCKETS_S):
                    out.append(
                        f"rewind_admin_http_request_duration_seconds_bucket{_labels((*k, ('le', str(b))))} {int(h[i])}"
                    )
                out.append(
                    f"rewind_admin_http_request_duration_seconds_bucket{_labels((*k, ('le', '+Inf')))} {int(h[-2])}"
                )
                out.append(f"rewind_admin_http_request_duration_seconds_count{_labels(k)} {int(h[-2])}")
                out.append(f"rewind_admin_http_request_duration_seconds_sum{_labels(k)} {h[-1]:.6f}")
        for name, (help_text, value) in gauges.items():
            out += [f"# HELP {name} {help_text}", f"# TYPE {name} gauge", f"{name} {value}"]
        return "\n".join(out) + "\n"
