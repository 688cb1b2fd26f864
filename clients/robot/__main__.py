"""``python -m clients.robot``: run one or two Pipers under the Rewind safeguard.

Ctrl-C / SIGTERM: the arms hold where they are (motors stay enabled, so nothing falls), the
session is closed and the program exits. SIGUSR1: emergency stop (0x150) on every arm.
``--simulate`` swaps each CAN channel for a simulated Piper on python-can's virtual bus (and each
camera for a test pattern), for a dry run of the whole chain without hardware. ``--resume-estop`` leaves an emergency stop, which
cuts the arm's motor power for a moment: only for an arm at rest, after the operator confirms it
is supported (``clients.robot.resume``, docs/robot.md).

When the session opens, the observation that robot.yaml maps (``observation.state``, the
cameras' crop/resize) is checked against what the policy reads; a mismatch stops the client
before the arms are enabled, with one message naming every problem, and exit status 2.

``--record DIR`` (monitor mode) writes each episode as a rollout record that ``rewind calibrate``
reads; ``--episodes N`` runs N episodes (one session each; an episode ends after ``--max-steps``
ticks or at Ctrl-C), ``--label-prompt`` asks for each episode's success/failure at its end.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import uuid
from contextlib import ExitStack
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, TextIO

import can

from clients.recording import DatasetBuffer, EpisodeBuffer, finish_dataset, next_episode_index, save_episode
from clients.robot.cameras import CameraError, OpenCVCamera, SimulatedCamera
from clients.robot.config import ConfigError, RobotConfig, load_config
from clients.robot.control import ControlLoop, Outcome, TickReport
from clients.robot.mapping import MappingError, ObservationLayout, PolicyInputs, observation_layout
from clients.robot.objects import ObjectStateReceiver
from clients.robot.piper import ARM_ACTION_DIM, ArmError, PiperArm, PiperBus
from clients.robot.recording import LabelPrompt, TickRecorder, recorded_policy
from clients.robot.resume import (
    Confirm,
    RestCriteria,
    confirm_on_terminal,
    confirmed_by_flag,
    resume_from_emergency_stop,
)
from clients.robot.safeguard import SafeguardClient, SafeguardError, Session
from clients.robot.simulated import SimulatedPiper
from services.common.channel import sync_channel

if TYPE_CHECKING:
    from rewind.data.lerobot import LeRobotWriter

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
    parser.add_argument(
        "--record", type=Path, default=None, metavar="DIR", help="record monitor-mode episodes into DIR"
    )
    parser.add_argument(
        "--dataset",
        type=Path,
        default=None,
        metavar="DIR",
        help="--record: also write the episodes as a LeRobot v3 dataset (a new directory)",
    )
    parser.add_argument("--episodes", type=int, default=1, help="episodes to run (one session each)")
    parser.add_argument(
        "--label-prompt",
        action="store_true",
        help="--record: ask for success/failure on stdin at the end of each episode",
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


def _layout(config: RobotConfig, session: Session) -> ObservationLayout:
    if session.policy is None:
        raise MappingError(
            "the safeguard did not say which policy the session steps (it has no inference service, "
            "or predates this client): the observation cannot be checked"
        )
    return observation_layout(config, session.policy)


def run(
    config: RobotConfig,
    *,
    simulate: bool = False,
    max_steps: int | None = None,
    confirm: Confirm | None = None,
    record: Path | None = None,
    episodes: int = 1,
    label_prompt: bool = False,
    dataset: Path | None = None,
    stdin: TextIO | None = None,
    prompt_out: TextIO | None = None,
) -> int:
    """Run the client; ``confirm`` given (``--resume-estop``): first leave any emergency stop."""
    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    if record is not None and config.safeguard.mode != "monitor":
        raise ConfigError(
            "--record records the plain policy for calibration: set safeguard.mode: monitor "
            f"(it is {config.safeguard.mode!r})"
        )
    if label_prompt and record is None:
        raise ConfigError("--label-prompt labels recorded episodes: it needs --record DIR")
    if dataset is not None and record is None:
        raise ConfigError("--dataset writes the recorded episodes as a dataset too: it needs --record DIR")
    if dataset is not None and dataset.exists() and any(dataset.iterdir()):
        raise ConfigError(f"--dataset {dataset} exists and is not empty: a dataset is written whole")
    if simulate:
        config = _simulated(config)
    prompt = LabelPrompt(stdin or sys.stdin, prompt_out or sys.stderr) if label_prompt else None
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
        cameras: list[OpenCVCamera | SimulatedCamera] = []
        for cam_cfg in config.cameras:
            cam = SimulatedCamera(cam_cfg) if simulate else OpenCVCamera(cam_cfg)
            stack.callback(cam.close)
            cameras.append(cam)

        receiver = None
        if config.objects is not None:
            host, port = config.objects.address
            receiver = stack.enter_context(
                ObjectStateReceiver(host, port, len(config.objects.names), max_age_s=config.objects.max_age_s)
            )
            log.info("object state: listening on %s:%d for %d values", *receiver.address, receiver.size)

        sg = config.safeguard
        channel = stack.enter_context(sync_channel(sg.target, max_message_bytes=sg.max_message_bytes))
        client = SafeguardClient(
            channel,
            action_dim=ARM_ACTION_DIM * len(arms),
            token=sg.token(),
            include_prediction=record is not None,
        )
        stack.callback(client.close_session)
        first_index = next_episode_index(record) if record is not None else 0
        quit_requested = False
        writer: LeRobotWriter | None = None
        for episode in range(episodes):
            session = client.open_session(
                robot_id=config.robot_id,
                policy_id=sg.policy_id,
                checkpoint_db=sg.checkpoint_db,
                calibration=sg.calibration,
                mode=sg.mode,
                config_overrides=sg.config_overrides,
            )
            if sg.model_settings is not None:
                try:
                    sg.model_settings.check_policy(session.policy_digest)
                except ValueError as exc:  # before the arms are enabled, as the layout check
                    raise ConfigError(f"safeguard.settings {sg.settings}: {exc}") from None
            layout = _layout(config, session)  # before the arms are enabled: a mismatch never moves them
            scene = config.scene(session.scene_frame)  # as the layout: before the arms move
            if session.scene_frame and config.objects is None and episode == 0:
                log.warning(
                    "the session's calibration has a scene detector (frame %r) but robot.yaml has no objects "
                    "section: it gets no scene and scores nothing (docs/robot.md)",
                    session.scene_frame,
                )
            client.set_step_inputs(environment_state=layout.environment_state, scene=scene)
            objects = receiver if layout.environment_state or scene is not None else None
            if receiver is not None and objects is None and episode == 0:
                log.warning(
                    "objects: neither the policy nor the safeguard settings read object state; unused"
                )
            if episode == 0:
                for arm in arms:
                    timeout = config.control.enable_timeout_s
                    if arm.name not in enabled:  # an arm --resume-estop resumed is enabled already
                        arm.enable(timeout)

            recorder = None
            if record is not None:
                assert session.policy is not None
                frames = None
                if dataset is not None:
                    frames = DatasetBuffer(tuple(name for name, _, _ in session.policy.cameras))
                    if writer is None:
                        writer = _dataset_writer(dataset, config, session.policy)
                        stack.callback(finish_dataset, writer)
                recorder = TickRecorder(EpisodeBuffer(recorded_policy(session.policy)), len(arms), frames)

            def on_tick(report: TickReport, recorder: TickRecorder | None = recorder) -> None:
                _log_tick(report)
                if recorder is not None:
                    recorder(report)

            loop = ControlLoop(
                arms,
                client,
                session_epoch=session.session_epoch,
                config=config.control,
                cameras=cameras,
                layout=layout,
                on_tick=on_tick,
                objects=objects,
            )
            stopped = _run_episode(loop, max_steps, stop_all_on_int=record is None or episode == episodes - 1)
            client.close_session()
            if recorder is not None:
                assert record is not None
                index = first_index + episode
                steps = recorder.buffer.steps
                label = prompt(index, steps) if prompt is not None else None
                save_episode(
                    record,
                    recorder.buffer,
                    episode_index=index,
                    task=config.robot_id,
                    seed=index,
                    success=label,
                )
                if writer is not None and recorder.frames is not None and recorder.frames.actions:
                    from rewind.data.lerobot import EpisodeMetadata

                    writer.add_episode(
                        recorder.frames.episode(
                            index=writer.num_episodes,
                            task=config.robot_id,
                            fps=config.control.rate_hz,
                            success=label,
                        ),
                        EpisodeMetadata(seed=index),
                    )
                missing = recorder.buffer.missing_predictions
                log.info(
                    "episode %d: %d steps recorded (%s)%s",
                    index,
                    steps,
                    "unlabelled" if label is None else ("success" if label else "failure"),
                    f", {missing} without a prediction" if missing else "",
                )
                quit_requested = prompt is not None and prompt.quit
            if loop.emergency_stopped or stopped or quit_requested:
                break
    return 0


def _dataset_writer(root: Path, config: RobotConfig, policy: PolicyInputs) -> LeRobotWriter:
    """A LeRobot v3 writer: the mapped state names, the arms' joint targets, the policy's cameras."""
    from rewind.data.lerobot import DatasetFeatures, LeRobotWriter  # only with --dataset: pyarrow

    features = DatasetFeatures(
        state_names=config.state_names,
        action_names=policy.action_names,
        cameras={name: (h, w) for name, h, w in policy.cameras},
        with_phase=False,
    )
    robot_type = "piper" if len(config.arms) == 1 else "bimanual_piper"
    return LeRobotWriter(root, fps=config.control.rate_hz, robot_type=robot_type, features=features)


def _run_episode(loop: ControlLoop, max_steps: int | None, *, stop_all_on_int: bool) -> bool:
    """Run one episode's loop with the signal handlers installed; True if the run must end.

    SIGINT ends the episode (and, when no recorded episode follows, the run); SIGTERM ends the
    run; SIGUSR1 is the emergency stop.
    """
    stop_all = False

    def _stop(signum: int, _frame: FrameType | None) -> None:
        nonlocal stop_all
        log.info("signal %d: holding position and stopping", signum)
        stop_all = stop_all or signum == signal.SIGTERM or stop_all_on_int
        loop.request_stop()

    def _estop(_signum: int, _frame: FrameType | None) -> None:
        try:
            loop.emergency_stop("SIGUSR1")
        except ArmError as exc:  # latched regardless; say loudly which arm may not have heard it
            log.critical("%s", exc)

    with ExitStack() as stack:
        stack.callback(loop.close)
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
    return stop_all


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
        return run(
            config,
            simulate=args.simulate,
            max_steps=args.max_steps,
            confirm=confirm,
            record=args.record,
            episodes=args.episodes,
            label_prompt=args.label_prompt,
            dataset=args.dataset,
        )
    except (ConfigError, ArmError, SafeguardError, CameraError, OSError) as exc:
        if args.debug:
            raise
        log.error("%s", " ".join(str(exc).splitlines()))
        return 2
    except KeyboardInterrupt:  # at a label prompt: the arms already hold, the session is closed
        log.info("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
