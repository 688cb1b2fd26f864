"""A Piper rig for tests: the real driver on one end of python-can's virtual bus, a simulated
Piper on the other. Each test gets its own channel name, so tests never hear each other."""

import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import can
import pytest

from clients.robot import protocol as p
from clients.robot.config import ArmConfig
from clients.robot.piper import PiperArm, PiperBus
from clients.robot.simulated import SimulatedPiper

FORBIDDEN = "0x471 with the disable flag or 0x159 with a disable code"


@dataclass
class Rig:
    sim: SimulatedPiper
    bus: PiperBus
    arm: PiperArm
    # A test that resumes from an e-stop on purpose says how many resets (0x150 0x02) it sent.
    resets_expected: int = 0


def disable_frames(sim: SimulatedPiper) -> list[p.Frame]:
    """Disable frames (they cut motor power): must never appear in what the client sent."""
    return [f for f in sim.received() if p.is_power_cutting(f) and f.arbitration_id != p.ID_EMERGENCY_STOP]


def reset_frames(sim: SimulatedPiper) -> list[p.Frame]:
    """0x150 0x02, the power-cutting reset: only ever sent by a deliberate resume."""
    return [f for f in sim.received([p.ID_EMERGENCY_STOP]) if p.is_power_cutting(f)]


def check_power_frames(r: Rig) -> None:
    assert not disable_frames(r.sim), FORBIDDEN
    assert len(reset_frames(r.sim)) == r.resets_expected, "unexpected 0x150 0x02 (power-cutting reset)"
    assert r.sim.resets_while_moving == 0, "a reset reached a moving arm (a real one would have dropped)"


def make_rig(name: str, **sim_kwargs) -> Rig:
    channel = f"test-{name}-{uuid.uuid4().hex}"
    sim = SimulatedPiper(can.Bus(interface="virtual", channel=channel), **sim_kwargs).start()
    config = ArmConfig(name=name, interface="virtual", channel=channel, speed_percent=100)
    bus = PiperBus.open(config).start()
    return Rig(sim=sim, bus=bus, arm=PiperArm(bus, config))


@pytest.fixture
def rig_factory() -> Iterator[Callable[..., Rig]]:
    """Make extra rigs inside a test (closed and checked at the end)."""
    made: list[Rig] = []

    def factory(name: str, **sim_kwargs) -> Rig:
        made.append(make_rig(name, **sim_kwargs))
        return made[-1]

    yield factory
    for r in made:
        r.bus.close()
        r.sim.close()
        check_power_frames(r)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig("left")
    yield r
    r.bus.close()
    r.sim.close()
    check_power_frames(r)


@pytest.fixture
def two_rigs() -> Iterator[tuple[Rig, Rig]]:
    left = make_rig("left")
    right = make_rig("right", initial_joints_rad=(0.2, 1.0, -1.0, 0.1, -0.3, 0.4), initial_gripper_m=0.05)
    yield left, right
    for r in (left, right):
        r.bus.close()
        r.sim.close()
        check_power_frames(r)
