"""Synthetic end-to-end: calibrate on successful rollouts, detect an injected failure, respawn."""

import numpy as np

from rewind.conformal import calibrate
from rewind.safeguard import DecisionKind, SafeguardConfig, SafeguardSession, piper_gripper_dims
from rewind.tide import TideSettings, tide_series


def test_detects_failure_and_respawns_to_latest_peaked_slot(synth, slot_db) -> None:
    D, HZ, K, rollout_factory = synth.D, synth.HZ, synth.K, synth.make_rollout
    scale = np.full(D, 0.5, np.float32)
    tide = TideSettings(scale)
    calib_eps = [rollout_factory(seed, 300) for seed in range(20)]
    series = [tide_series(r.chunks, tide) for r in calib_eps]
    cal = calibrate(
        series, tide=tide, chunk_size=K, policy_digest="policy-x", alpha=0.05, trim=0, mode="episode_max"
    )
    assert np.isfinite(cal.threshold)

    fail_at = 250
    ro = rollout_factory(777, 320, fail_at=fail_at)
    config = SafeguardConfig.paper(control_hz=HZ, peak_gap_s=1.0, max_joint_speed_rad_s=0.5, cooldown_s=0.5)
    session = SafeguardSession(config, cal, slot_db)
    position = ro.reference[0].copy()
    respawn = None
    executed = []
    for t in range(len(ro.chunks)):
        dec = session.step(ro.chunks[t], ro.features[t], position)
        if t < fail_at:
            assert not dec.failing, f"false alarm at step {t}: {dec.tide} > {dec.threshold}"
            assert dec.kind is DecisionKind.ACT
        if dec.respawn is not None:
            respawn = (t, dec)
            break
        executed.append(dec.action)
        position = dec.action
    assert respawn is not None, "the failure was never flagged"
    t_fire, dec = respawn
    assert fail_at <= t_fire <= fail_at + 3
    plan = dec.respawn
    # latest peaked slot: "lift" peaks near step 180 (> 30 steps before 250); its t* is its best match
    assert plan.slot_index == 2
    assert plan.slot_name == "lift"
    t_star = int(session._tracker.best_step[2])
    assert abs(t_star - 180) <= 6
    np.testing.assert_array_equal(plan.target_action, executed[t_star])
    # speed-limited trajectory from the current joint state, ending at the snapshot
    traj = plan.trajectory
    steps = np.diff(np.concatenate([position[None], traj]), axis=0)
    limit = np.full(D, 0.5 / HZ)
    limit[list(piper_gripper_dims(D))] = config.max_gripper_speed_m_s / HZ
    assert (np.abs(steps) <= limit + 1e-6).all()
    np.testing.assert_array_equal(traj[-1], plan.target_action)
    np.testing.assert_array_equal(dec.action, traj[0])


def test_core_imports_no_torch_grpc_or_fastapi() -> None:
    import subprocess
    import sys

    code = (
        "import sys; import rewind.ensembler, rewind.tide, rewind.conformal, rewind.templates, rewind.slots, "
        "rewind.safeguard, rewind.keyframes; "
        "bad = [m for m in ('torch', 'grpc', 'fastapi', 'sklearn', 'scipy') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
