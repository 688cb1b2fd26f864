"""Trace the respawns of one safeguarded sim episode: for each, the step, the detector that
fired it, the target, the rows planned (and the lift's legs with ``respawn_lift_m``), each arm's
tool point and gripper opening, and the environment state when it starts and when it ends.

    python tools/trace_respawns.py --model handover/act --condition paper --seed 500006 \\
        --set respawn_lift_m=0.06

The configuration is the product default with the model's own settings (``safeguard.json``),
then each ``--set key=value`` (`SafeguardConfig.with_overrides`). For diagnosis on tuning seeds
(500000+); it decides nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> int:
    import torch
    from rich.console import Console

    from rewind.conformal import Calibration
    from rewind.eval.records import make_env_for
    from rewind.kinematics import tool_pose
    from rewind.model_settings import ModelSettings
    from rewind.policies import load_policy
    from rewind.safeguard import SafeguardConfig, SafeguardSession
    from rewind.scene import scene_points
    from rewind.sim.perturbations import condition_perturbations
    from rewind.templates import CheckpointDB

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="pick_place/act", help="<task>/<name> under rewind/artifacts")
    p.add_argument("--condition", default="paper", help="none, perturb or paper")
    p.add_argument("--seed", type=int, default=500000)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    args = p.parse_args()
    say = Console(highlight=False, soft_wrap=True, markup=False).print  # plain lines
    torch.set_num_threads(1)
    task = args.model.split("/")[0]
    pdir = Path("rewind/artifacts") / args.model
    try:
        policy = load_policy(pdir)
        cal = Calibration.load(pdir / "calibration" / "detectors.json")
        db = CheckpointDB.load(pdir / "recovery_db")
        settings = ModelSettings.of_model(pdir)
    except (OSError, ValueError) as e:
        raise SystemExit(f"--model {args.model}: {e}") from None
    overrides: dict[str, object] = dict(settings.overrides) if settings is not None else {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        overrides[key] = value
    try:
        config = SafeguardConfig(control_hz=policy.spec.control_hz).with_overrides(overrides)
        session = SafeguardSession(config, cal, db)
        (pert,) = condition_perturbations(task, args.condition, [args.seed])
    except ValueError as e:
        raise SystemExit(str(e)) from None
    env = make_env_for(task, policy, pert)
    frame = settings.scene_frame if settings is not None else None
    frame = frame or (cal.detectors.scene_frame if cal.detectors is not None else "") or None
    scene = None if frame is None else scene_points(env.spec.env_state_names, frame)
    names = env.spec.env_state_names
    pos_idx = np.asarray(policy.spec.position_indices)

    def state(obs: object) -> str:
        values = getattr(obs, "environment_state", None)
        if values is None:
            return "(no environment state)"
        return " ".join(f"{n}={v:.3f}" for n, v in zip(names, values, strict=True))

    policy.reset()
    session.reset_episode()
    obs = env.reset(args.seed)
    ends: int | None = None
    success, t = False, 0
    try:
        for t in range(env.spec.max_steps):
            position = obs.state[pos_idx].astype(np.float32)
            chunk = feature = None
            if session.needs_chunk or session.wants_feature:
                chunk, feature = policy.predict_chunk(obs)
            d = (
                session.step(chunk, feature, position)
                if scene is None
                else session.step(chunk, feature, position, scene=scene(obs))
            )
            if d.respawn is not None:
                rows = d.respawn.trajectory.shape[0]
                legs = session.lift_legs
                say(f"step {t}: respawn to {d.respawn.slot_name!r} fired by {d.detector or '-'}, {rows} rows"
                      + (f" (open {legs[0]}, lift {legs[1]}, travel {legs[2]})" if legs else ""))  # fmt: skip
                for a in range(position.shape[0] // 7):
                    tcp = tool_pose(position[7 * a : 7 * a + 6].astype(np.float64))[:3, 3]
                    say(
                        f"  arm {a}: tool {np.round(tcp, 3).tolist()} m (base frame), gripper {position[7 * a + 6]:.3f} m"
                    )
                say(f"  scene at the start: {state(obs)}")
                ends = t + rows
            if ends is not None and t == ends:
                say(f"  scene at the end (step {t}): {state(obs)}")
                ends = None
            obs, _, terminated, truncated, info = env.step(d.action.astype(np.float32))
            success = bool(getattr(info, "success", False))
            if terminated or truncated:
                break
    finally:
        env.close()
    say(f"{'success' if success else 'failure'} after {t + 1} steps, {session.respawn_count} respawns")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
