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

FORBIDDEN = "0x471 with the disable flag or 0x159 with the disable code"


@dataclass
class Rig:
    sim: SimulatedPiper
    bus: PiperBus
    arm: PiperArm


def disable_frames(sim: SimulatedPiper) -> list[p.Frame]:
    """Frames that would cut motor power: must never appear in what the client sent."""
    return [
        f
        for f in sim.received([p.ID_MOTOR_ENABLE, p.ID_GRIPPER_CONTROL])
        if (f.arbitration_id == p.ID_MOTOR_ENABLE and f.data[1] == p.MOTOR_FLAG_DISABLE)
        or (f.arbitration_id == p.ID_GRIPPER_CONTROL and f.data[6] == p.GRIPPER_CODE_DISABLE)
    ]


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
        assert not disable_frames(r.sim), FORBIDDEN


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig("left")
    yield r
    r.bus.close()
    r.sim.close()
    assert not disable_frames(r.sim), FORBIDDEN


@pytest.fixture
def two_rigs() -> Iterator[tuple[Rig, Rig]]:
    left = make_rig("left")
    right = make_rig("right", initial_joints_rad=(0.2, 1.0, -1.0, 0.1, -0.3, 0.4), initial_gripper_m=0.05)
    yield left, right
    for r in (left, right):
        r.bus.close()
        r.sim.close()
        assert not disable_frames(r.sim), FORBIDDEN
