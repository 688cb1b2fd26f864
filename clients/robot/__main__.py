"""``python -m clients.robot``: run one or two Pipers under the Rewind safeguard.

Ctrl-C / SIGTERM: the arms hold where they are (motors stay enabled, so nothing falls), the
session is closed and the program exits. SIGUSR1: emergency stop (0x150) on every arm.
``--simulate`` swaps each CAN channel for a simulated Piper on python-can's virtual bus, for a
dry run of the whole chain without hardware. ``--resume-estop`` leaves an emergency stop, which
cuts the arm's motor power for a moment: only for an arm at rest, after the operator confirms it
is supported (``clients.robot.resume``, docs/robot.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import uuid
from contextlib import ExitStack
from types import FrameType

import can

from clients.robot.cameras import CameraError, OpenCVCamera
from clients.robot.config import ConfigError, RobotConfig, load_config
from clients.robot.control import ControlLoop, Outcome, TickReport
from clients.robot.piper import ARM_ACTION_DIM, ArmError, PiperArm, PiperBus
from clients.robot.resume import (
    Confirm,
    RestCriteria,
    confirm_on_terminal,
    confirmed_by_flag,
    resume_from_emergency_stop,
)
from clients.robot.safeguard import SafeguardClient, SafeguardError
from clients.robot.simulated import SimulatedPiper
from services.common.channel import sync_channel

log = logging.getLogger("clients.robot")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m clients.robot", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="robot config (.yaml, .yml or .json)")
    parser.add_argument("--simulate", action="store_true", help="simulated Pipers on a virtual CAN bus")
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many control ticks")
    parser.add_argument(
        "--resume-estop",
        action="store_true",
        help="leave an emergency stop. This CUTS MOTOR POWER for a moment (the vendor's reset, 0x150 0x02): "
        "refused unless the arm is at rest, and asks you to confirm it is supported",
    )
    parser.add_argument(
        "--confirm-arm-supported",
        action="store_true",
        help="with --resume-estop: confirm without a prompt that every stopped arm rests on its support "
        "or is held (needed when standard input is not a terminal)",
    )
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return parser.parse_args(argv)


def _simulated(config: RobotConfig) -> RobotConfig:
    suffix = uuid.uuid4().hex[:8]  # virtual channels are process-global: keep runs apart
    arms = tuple(
        dataclasses.replace(a, interface="virtual", channel=f"rewind-sim-{a.name}-{suffix}", bus_options={})
        for a in config.arms
    )
    return dataclasses.replace(config, arms=arms)


def _log_tick(report: TickReport) -> None:
    if report.outcome is Outcome.HOLD:
        log.debug(
            "tick %d step %s: hold (%s) %s", report.tick, report.step_index, report.hold_reason, report.detail
        )


def run(
    config: RobotConfig,
    *,
    simulate: bool = False,
    max_steps: int | None = None,
    confirm: Confirm | None = None,
) -> int:
    """Run the client; ``confirm`` given (``--resume-estop``): first leave any emergency stop."""
    if simulate:
        config = _simulated(config)
    with ExitStack() as stack:
        if simulate:
            for arm_cfg in config.arms:
                sim = SimulatedPiper(can.Bus(interface="virtual", channel=arm_cfg.channel))
                stack.enter_context(sim)
        arms = []
        for arm_cfg in config.arms:
            bus = stack.enter_context(PiperBus.open(arm_cfg))
            arms.append(PiperArm(bus, arm_cfg))
        enabled: set[str] = set()
        if confirm is not None:
            # Before the session opens: the operator's confirmation may take a while.
            enabled = _resume_stopped_arms(arms, config, confirm)
        cameras = []
        for cam_cfg in config.cameras:
            cam = OpenCVCamera(cam_cfg)
            stack.callback(cam.close)
            cameras.append(cam)

        sg = config.safeguard
        channel = stack.enter_context(sync_channel(sg.target, max_message_bytes=sg.max_message_bytes))
        client = SafeguardClient(channel, action_dim=ARM_ACTION_DIM * len(arms), token=sg.token())
        session = client.open_session(
            robot_id=config.robot_id,
            policy_id=sg.policy_id,
            checkpoint_db=sg.checkpoint_db,
            calibration=sg.calibration,
            mode=sg.mode,
        )
        stack.callback(client.close_session)

        for arm in arms:
            if arm.name not in enabled:
                arm.enable(config.control.enable_timeout_s)

        loop = ControlLoop(
            arms,
            client,
            session_epoch=session.session_epoch,
            config=config.control,
            cameras=cameras,
            on_tick=_log_tick,
        )
        stack.callback(loop.close)

        def _stop(signum: int, _frame: FrameType | None) -> None:
            log.info("signal %d: holding position and stopping", signum)
            loop.request_stop()

        def _estop(_signum: int, _frame: FrameType | None) -> None:
            try:
                loop.emergency_stop("SIGUSR1")
            except ArmError as exc:  # latched regardless; say loudly which arm may not have heard it
                log.critical("%s", exc)

        for signum, handler in ((signal.SIGINT, _stop), (signal.SIGTERM, _stop), (signal.SIGUSR1, _estop)):
            stack.callback(signal.signal, signum, signal.signal(signum, handler))
        stats = loop.run(max_ticks=max_steps)
        log.info(
            "stopped after %d ticks: %d act, %d respawn rows, holds %s, overruns %d",
            stats.ticks,
            stats.acts,
            stats.respawn_rows,
            {k.value: v for k, v in stats.holds.items()},
            stats.overruns,
        )
    return 0


def _resume_stopped_arms(arms: list[PiperArm], config: RobotConfig, confirm: Confirm) -> set[str]:
    """--resume-estop: leave the emergency stop of every arm that reports one; returns those enabled."""
    timeout = config.control.enable_timeout_s
    criteria = RestCriteria(feedback_timeout_s=max(0.1, config.control.feedback_timeout_ms / 1000.0))
    resumed = set()
    for arm in arms:
        fb = arm.bus.wait_for(lambda s: s.status is not None, timeout)
        if fb is None:
            continue  # no status at all: the enable step reports it
        if not fb.in_emergency_stop:
            log.info("arm %s: not in an emergency stop, nothing to resume", arm.name)
            continue
        resume_from_emergency_stop(arm, confirm, timeout_s=timeout, criteria=criteria)
        log.warning("arm %s: left the emergency stop and enabled at its measured pose", arm.name)
        resumed.add(arm.name)
    return resumed


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        if args.confirm_arm_supported and not args.resume_estop:
            raise ConfigError("--confirm-arm-supported only goes with --resume-estop")
        confirm: Confirm | None = None
        if args.resume_estop:
            # Decided before anything touches a bus: without a terminal and without the flag, refuse.
            confirm = confirmed_by_flag if args.confirm_arm_supported else confirm_on_terminal()
        config = load_config(args.config)
        return run(config, simulate=args.simulate, max_steps=args.max_steps, confirm=confirm)
    except (ConfigError, ArmError, SafeguardError, CameraError) as exc:
        if args.debug:
            raise
        log.error("%s", " ".join(str(exc).splitlines()))
        return 2


if __name__ == "__main__":
    sys.exit(main())
