import urllib.request

import pytest

from services.common.metrics import MetricsHttpServer


def test_http_endpoint_serves_metrics_and_404_elsewhere():
    srv = MetricsHttpServer(lambda: "z_total 1.0\n")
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
