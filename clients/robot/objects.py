"""Object state from a tracker: the values a policy reads as ``environment_state``, and the scene.

A simulator knows where every object is; a robot only knows what a tracker (fiducial markers, a
pose estimator, a motion-capture system) tells it. The tracker runs as its own process and sends
each estimate as one UDP datagram to the robot client, which keeps the latest one. The datagram
is little-endian:

    bytes 0-3   magic ``b"RWO1"``
    bytes 4-7   uint32 sequence number, one more per estimate (it wraps at 2**32)
    bytes 8-    N float32 values, in the order robot.yaml's ``objects.names`` lists them

Nothing else is accepted: a datagram of the wrong size, with another magic, with a non-finite
value, or older than the latest one while that one is still fresh (its sequence number is not
ahead of it, modulo 2**32; after a pause, a restarted tracker's first estimate is taken) is
dropped and counted. An estimate older than ``objects.max_age_ms`` when a tick reads it is no
estimate: a tick that needs one holds the arm instead (``HoldReason.OBJECTS_LOST``), as it does on
lost arm feedback; the policy never acts on where an object used to be.

The values serve two readers. A policy trained with ``observation.environment_state`` gets them
as that vector (the names must be the policy's, in its order). A model whose safeguard settings
match checkpoints to the scene (``scene_frame``, ``scene_match_m``: docs/recovery.md) gets the
object points made from them (`rewind.scene.scene_points`: each ``<name>_x, _y[, _z]``
group is a point, in metres).

``send_estimate`` is the sender's half, for a tracker written in Python and for the tests.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float32]

MAGIC = b"RWO1"
_HEADER = struct.Struct("<4sI")
_WRAP = 1 << 32


def parse_address(text: str) -> tuple[str, int]:
    """``"host:port"`` -> (host, port); ValueError for anything else (port 0..65535)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"not host:port: {text!r}")
    return host, int(port)


def encode_estimate(sequence: int, values: Sequence[float] | FloatArray) -> bytes:
    """One datagram: the header, then ``values`` as little-endian float32."""
    v = np.ascontiguousarray(values, dtype="<f4")
    if v.ndim != 1:
        raise ValueError(f"values must be 1-D, got shape {v.shape}")
    return _HEADER.pack(MAGIC, sequence % _WRAP) + v.tobytes()


def send_estimate(
    sock: socket.socket, address: tuple[str, int], sequence: int, values: Sequence[float]
) -> None:
    """Send one estimate from ``sock`` (a UDP socket) to the robot client at ``address``."""
    sock.sendto(encode_estimate(sequence, values), address)


@dataclass(slots=True)
class ObjectStats:
    """Datagrams kept, and dropped by reason."""

    received: int = 0
    wrong_size: int = 0
    wrong_magic: int = 0
    not_finite: int = 0
    out_of_order: int = 0


class ObjectStateReceiver:
    """Listens on a UDP address and keeps the latest valid estimate of ``size`` values.

    The socket is read on a background thread; ``latest()`` (from the control loop) returns a copy
    of the newest estimate, or None when there is none younger than ``max_age_s``. ``clock`` is the
    monotonic clock arrivals are stamped with and ages measured on (the tracker's own clock is never
    compared with ours).
    """

    def __init__(
        self,
        host: str,
        port: int,
        size: int,
        *,
        max_age_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if size < 1:
            raise ValueError(f"size must be at least 1, got {size}")
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be positive, got {max_age_s}")
        self.size = int(size)
        self.max_age_s = float(max_age_s)
        self._clock = clock
        self._expected = _HEADER.size + 4 * self.size
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise OSError(f"objects.listen {host}:{port}: cannot listen there: {exc}") from None
        self._sock.settimeout(0.1)
        self._lock = threading.Lock()
        self._values = np.zeros(self.size, dtype=np.float32)
        self._arrived: float | None = None
        self._sequence: int | None = None
        self.stats = ObjectStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="objects", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port): the port is the system's choice when 0 was asked for."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def latest(self, now: float | None = None) -> FloatArray | None:
        """A copy of the newest estimate, None when there is none or it is older than max_age_s."""
        t = self._clock() if now is None else now
        with self._lock:
            if self._arrived is None or t - self._arrived > self.max_age_s:
                return None
            return self._values.copy()

    def age_s(self, now: float | None = None) -> float | None:
        """Seconds since the newest estimate arrived (None: none yet)."""
        t = self._clock() if now is None else now
        with self._lock:
            return None if self._arrived is None else t - self._arrived

    def accept(self, datagram: bytes) -> bool:
        """Take one datagram (what the thread does with each); False if it was dropped."""
        if len(datagram) != self._expected:
            self.stats.wrong_size += 1
            return False
        magic, seq = _HEADER.unpack_from(datagram)
        if magic != MAGIC:
            self.stats.wrong_magic += 1
            return False
        values = np.frombuffer(datagram, dtype="<f4", offset=_HEADER.size)
        if not np.all(np.isfinite(values)):
            self.stats.not_finite += 1
            return False
        now = self._clock()
        with self._lock:
            last = self._sequence
            fresh = last is not None and self._arrived is not None and now - self._arrived <= self.max_age_s
            # Order matters among fresh estimates only: after a pause the tracker may have restarted.
            if fresh and last is not None and not 0 < (seq - last) % _WRAP < _WRAP // 2:
                self.stats.out_of_order += 1
                return False
            self._values[...] = values
            self._sequence = seq
            self._arrived = now
            self.stats.received += 1
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                datagram = self._sock.recv(self._expected + 1)  # one more: a longer one is seen as such
            except TimeoutError:
                continue
            except OSError:
                if not self._stop.is_set():
                    log.exception("objects: the socket failed; no further estimates")
                return
            self.accept(datagram)

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        self._thread.join(timeout=1.0)

    def __enter__(self) -> ObjectStateReceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m clients.robot.objects``: send fixed estimates at a rate, or listen and print.

    A stand-in tracker for a dry run (``--simulate``) of a policy that reads environment_state, and
    a way to see what a real tracker sends before the robot runs on it.
    """
    import argparse
    import sys

    p = argparse.ArgumentParser(
        prog="python -m clients.robot.objects",
        description="send fixed object estimates, or listen and print them",
    )
    sub = p.add_subparsers(dest="command", required=True)
    send = sub.add_parser("send", help="send the same estimate at --rate Hz until interrupted")
    send.add_argument("--to", required=True, help="host:port, robot.yaml's objects.listen")
    send.add_argument("--values", required=True, help="comma-separated floats, in objects.names order")
    send.add_argument("--rate", type=float, default=30.0, help="estimates per second (default 30)")
    send.add_argument("--count", type=int, default=0, help="stop after this many (0: until interrupted)")
    listen = sub.add_parser("listen", help="print the estimates arriving at an address")
    listen.add_argument("--at", required=True, help="host:port to listen on")
    listen.add_argument("--size", type=int, required=True, help="values per estimate")
    listen.add_argument("--count", type=int, default=10, help="stop after this many (default 10)")
    args = p.parse_args(argv)

    try:
        if args.command == "send":
            to = parse_address(args.to)
            try:
                values = [float(v) for v in args.values.split(",")]
            except ValueError:
                raise ValueError(f"--values must be comma-separated numbers, got {args.values!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError("--values must be finite")
            if not (math.isfinite(args.rate) and args.rate > 0):
                raise ValueError(f"--rate must be positive, got {args.rate}")
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                seq = 0
                while args.count == 0 or seq < args.count:
                    seq += 1
                    send_estimate(tx, to, seq, values)
                    time.sleep(1.0 / args.rate)
            return 0
        host, port = parse_address(args.at)
        with ObjectStateReceiver(host, port, args.size, max_age_s=1.0) as r:
            seen = 0
            while seen < args.count:
                before = r.stats.received
                time.sleep(0.01)
                if r.stats.received > before:
                    seen += 1
                    got = r.latest()
                    print(" ".join(f"{v:.4f}" for v in got) if got is not None else "-")  # noqa: T201
        return 0
    except (ValueError, OSError) as exc:
        print(f"objects: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
