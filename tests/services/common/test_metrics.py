import urllib.request

import pytest

from services.common.metrics import Histogram, MetricsHttpServer, Registry


def test_histogram_buckets_are_cumulative_and_le_inclusive():
    h = Histogram("x_seconds", "help", buckets=(0.001, 0.01))
    for v in (0.0005, 0.001, 0.005, 0.5):
        h.observe(v)
    lines = h.render()
    assert 'x_seconds_bucket{le="0.001"} 2' in lines
    assert 'x_seconds_bucket{le="0.01"} 3' in lines
    assert 'x_seconds_bucket{le="+Inf"} 4' in lines
    assert "x_seconds_count 4" in lines
    assert any(line.startswith("x_seconds_sum 0.5065") for line in lines)
    assert h.count() == 4


def test_histogram_rejects_unsorted_buckets():
    with pytest.raises(ValueError, match="increasing"):
        Histogram("x", "h", buckets=(0.1, 0.01))


def test_counter_labels_are_escaped():
    r = Registry()
    c = r.counter("y_total", "help")
    c.inc((("kind", 'a"b'),), 2)
    assert 'y_total{kind="a\\"b"} 2' in r.render()


def test_http_endpoint_serves_metrics_and_404_elsewhere():
    r = Registry()
    r.counter("z_total", "help").inc()
    srv = MetricsHttpServer(r.render)
    srv.start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/metrics", timeout=5) as resp:
            assert resp.status == 200
            assert "z_total 1" in resp.read().decode()
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/other", timeout=5)
        assert err.value.code == 404
        err.value.close()  # the error carries the open response
    finally:
        srv.stop()
