"""Prometheus text exposition without a client library: counters, fixed-bucket histograms, and a
tiny HTTP endpoint for processes that are not HTTP servers themselves (the gRPC services).

Observing is a lock, a short loop over the buckets and two additions: cheap enough for the
30 Hz step. Values are cumulative since the process started, as Prometheus expects.
"""

from __future__ import annotations

import bisect
import threading
from collections import defaultdict
from collections.abc import Callable, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)

Labels = tuple[tuple[str, str], ...]


def format_labels(labels: Labels) -> str:
    if not labels:
        return ""
    inner = ",".join(
        f'{k}="{v.replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"' for k, v in labels
    )
    return "{" + inner + "}"


class Counter:
    def __init__(self, name: str, help_text: str) -> None:
        self.name, self.help = name, help_text
        self._lock = threading.Lock()
        self._values: defaultdict[Labels, float] = defaultdict(float)

    def inc(self, labels: Labels = (), amount: float = 1.0) -> None:
        with self._lock:
            self._values[labels] += amount

    def render(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} counter"]
        with self._lock:
            out += [f"{self.name}{format_labels(k)} {v:g}" for k, v in sorted(self._values.items())]
        return out


class Histogram:
    """Cumulative buckets per label set; ``observe`` takes seconds."""

    def __init__(self, name: str, help_text: str, buckets: Sequence[float] = LATENCY_BUCKETS_S) -> None:
        if list(buckets) != sorted(buckets) or not buckets:
            raise ValueError("buckets must be a non-empty increasing sequence")
        self.name, self.help = name, help_text
        self._buckets = tuple(float(b) for b in buckets)
        self._lock = threading.Lock()
        # per label set: counts per bucket (non-cumulative; the +Inf slot last), then the sum
        self._data: dict[Labels, list[float]] = {}

    def observe(self, seconds: float, labels: Labels = ()) -> None:
        i = bisect.bisect_left(self._buckets, seconds)
        with self._lock:
            d = self._data.get(labels)
            if d is None:
                d = self._data[labels] = [0.0] * (len(self._buckets) + 2)
            d[i] += 1
            d[-1] += seconds

    def count(self, labels: Labels = ()) -> int:
        with self._lock:
            d = self._data.get(labels)
            return 0 if d is None else int(sum(d[:-1]))

    def render(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        with self._lock:
            for labels, d in sorted(self._data.items()):
                running = 0.0
                for b, n in zip((*self._buckets, float("inf")), d[:-1], strict=True):
                    running += n
                    le = "+Inf" if b == float("inf") else f"{b:g}"
                    out.append(f"{self.name}_bucket{format_labels((*labels, ('le', le)))} {running:g}")
                out.append(f"{self.name}_count{format_labels(labels)} {running:g}")
                out.append(f"{self.name}_sum{format_labels(labels)} {d[-1]:.6f}")
        return out


class Registry:
    def __init__(self) -> None:
        self._metrics: list[Counter | Histogram] = []

    def counter(self, name: str, help_text: str) -> Counter:
        m = Counter(name, help_text)
        self._metrics.append(m)
        return m

    def histogram(self, name: str, help_text: str, buckets: Sequence[float] = LATENCY_BUCKETS_S) -> Histogram:
        m = Histogram(name, help_text, buckets)
        self._metrics.append(m)
        return m

    def render(self, extra: Sequence[str] = ()) -> str:
        lines: list[str] = []
        for m in self._metrics:
            lines += m.render()
        return "\n".join([*lines, *extra]) + "\n"


class MetricsHttpServer:
    """``GET /metrics`` on its own thread (binds loopback unless told otherwise); port 0 picks one."""

    def __init__(self, render: Callable[[], str], host: str = "127.0.0.1", port: int = 0) -> None:
        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                if self.path.split("?")[0] != "/metrics":
                    self.send_error(404)
                    return
                body = render().encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/plain; version=0.0.4")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:
                pass  # scrapes every few seconds would flood the log

        self._server = ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self.port = int(self._server.server_address[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="metrics-http", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
