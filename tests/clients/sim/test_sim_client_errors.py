"""The sim client reports a safeguard it cannot use in one line (exit 2); --debug shows the traceback."""

from concurrent import futures

import grpc
import pytest

pytest.importorskip("rewind.sim")  # (it picks the headless GL backend before importing mujoco)

from clients.sim.__main__ import main
from clients.sim.link import LinkError


@pytest.fixture
def dead_target() -> str:
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    server.stop(grace=None).wait()  # a port nobody listens on any more
    return f"127.0.0.1:{port}"


def test_unreachable_safeguard_is_one_line(dead_target, capsys):
    argv = ["--safeguard", dead_target, "--episodes", "1", "--as-fast-as-possible", "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(
        f"python -m clients.sim: error: {dead_target}: OpenSession failed: UNAVAILABLE: "
    )


def test_debug_shows_the_traceback(dead_target):
    with pytest.raises(LinkError, match="OpenSession failed: UNAVAILABLE"):
        main(["--safeguard", dead_target, "--episodes", "1", "--as-fast-as-possible", "--quiet", "--debug"])


def test_a_refused_session_says_why(capsys):
    """A live server that refuses (here: no such service) is named with its status code."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        assert main(["--safeguard", f"127.0.0.1:{port}", "--as-fast-as-possible", "--quiet"]) == 2
    finally:
        server.stop(grace=None)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "OpenSession failed: UNIMPLEMENTED" in err[0]
