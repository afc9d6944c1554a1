"""Procedural motions, virtual-IMU synthesis and the noise model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mobileposer_export.synth.imu import (
    ACC_SMOOTH_N, SENSOR_JOINTS, contact_labels, sensor_points, synthesize, synthesize_acc, velocity_targets,
)
from mobileposer_export.synth.motion import KINDS, LOCOMOTION_KINDS, TERRAIN_KINDS, generate, scaled_skeleton
from mobileposer_export.synth.noise import NoiseModel, apply_noise
from mobileposer_export.synth.rig import KNEE_LIMITS
from reference_runtime.constants import ACC_SCALE, COMBOS, FPS, LEFT_FOOT, RIGHT_FOOT, site_mask
from reference_runtime.body.rotations import axis_angle_to_matrix, local_to_global, matrix_to_axis_angle
from reference_runtime.body.skeleton import default_skeleton


@pytest.fixture(scope="module")
def motions():
    return {kind: generate(kind, 12.0, seed=11) for kind in KINDS}


def _rigid_motion(frames, tran, root_rot):
    pose = np.tile(np.eye(3), (frames, 24, 1, 1))
    pose[:, 0] = root_rot
    return pose, tran


def test_sensor_on_rigid_body_with_constant_acceleration_reads_that_acceleration():
    frames = 60
    t = np.arange(frames) / FPS
    a = np.array([1.5, -0.7, 2.5])
    v0 = np.array([0.3, 0.0, -0.2])
    tran = 0.5 * a * t[:, None] ** 2 + v0 * t[:, None]
    pose, tran = _rigid_motion(frames, tran, np.tile(axis_angle_to_matrix(np.array([0.2, 0.5, -0.1])), (frames, 1, 1)))
    out = synthesize(pose, tran, default_skeleton())
    acc = out["acc"][:, :5]
    np.testing.assert_allclose(acc[1:-1], np.broadcast_to(a, acc[1:-1].shape), atol=1e-3)
    np.testing.assert_array_equal(acc[[0, -1]], 0.0)  # the release leaves the edge frames at zero
    np.testing.assert_allclose(out["imu"][:, :15].reshape(frames, 5, 3)[1:-1] * ACC_SCALE, acc[1:-1], atol=1e-5)


def test_rotating_rigid_body_gives_the_smoothed_centripetal_acceleration():
    frames, omega = 90, 2.0  # rad/s about the vertical
    t = np.arange(frames) / FPS
    rot = axis_angle_to_matrix(np.stack([np.zeros(frames), omega * t, np.zeros(frames)], 1))
    pose, tran = _rigid_motion(frames, np.zeros((frames, 3)), rot)
    skeleton = default_skeleton()
    out = synthesize(pose, tran, skeleton)
    # each sensor point moves on a circle of radius r (its horizontal offset from the axis); a second
    # difference over n frames of such a circle is -omega^2 r scaled by sinc^2(omega n dt / 2)
    n = ACC_SMOOTH_N
    points = sensor_points(local_to_global(pose), out["joints"].astype(np.float64), skeleton)
    points0 = points[:, :, [0, 2]]
    h = n / FPS
    factor = (2 - 2 * np.cos(omega * h)) / h ** 2
    expected = -factor * points0  # centripetal, toward the axis (the origin)
    acc = out["acc"][n:-n][:, :, [0, 2]]
    np.testing.assert_allclose(acc, expected[n:-n], atol=2e-3)
    np.testing.assert_allclose(out["acc"][n:-n, :, 1], 0.0, atol=1e-4)


def test_smoothed_acceleration_matches_the_release_rule_on_random_points():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(40, 2, 3))
    acc = synthesize_acc(p, fps=30.0, smooth_n=4)
    for t in range(40):
        if t in (0, 39):
            want = np.zeros((2, 3))
        elif 4 <= t < 36:
            want = (p[t - 4] + p[t + 4] - 2 * p[t]) * 900 / 16
        else:
            want = (p[t - 1] + p[t + 1] - 2 * p[t]) * 900
        np.testing.assert_allclose(acc[t], want, atol=1e-9)


def test_imu_layout_orientations_are_the_site_bones_global_rotations(motions):
    m = motions["walk"]
    out = synthesize(m.pose, m.tran, m.skeleton)
    glob = local_to_global(m.pose.astype(np.float64))
    ori = out["imu"][:, 15:].reshape(-1, 5, 3, 3)
    np.testing.assert_allclose(ori, glob[:, list(SENSOR_JOINTS[:5])], atol=1e-5)
    assert SENSOR_JOINTS == (18, 19, 1, 2, 15, 0)


def test_velocity_targets_follow_the_release_definition(motions):
    m = motions["run"]
    out = synthesize(m.pose, m.tran, m.skeleton)
    vel = out["velocity"]
    np.testing.assert_array_equal(vel[0], 0.0)
    np.testing.assert_allclose(vel[1:, 0], np.diff(m.tran, axis=0) * 15.0, atol=1e-4)
    root = out["joints"] - out["joints"][:, :1]
    np.testing.assert_allclose(vel[1:, 1:], np.diff(root, axis=0)[:, 1:] * 15.0, atol=1e-4)
    np.testing.assert_allclose(velocity_targets(root, m.tran), vel, atol=1e-4)


@pytest.mark.parametrize("kind", KINDS)
def test_planted_feet_stay_put_and_nothing_sinks(motions, kind):
    m = motions[kind]
    joints = m.joints()
    feet = joints[:, [LEFT_FOOT, RIGHT_FOOT]]
    planted = m.contact[1:] & m.contact[:-1]
    moved = np.linalg.norm(np.diff(feet, axis=0), axis=-1)
    assert moved[planted].max(initial=0.0) < 1e-3
    if kind in TERRAIN_KINDS:  # planted on the terrain: above the floor, never below it
        assert feet[..., 1][m.contact].min() > -1e-4 and feet[..., 1][m.contact].max() > 0.1
    else:
        assert feet[..., 1][m.contact].max(initial=0.0) < 1e-3  # planted means on the floor
    assert joints[..., 1].min() > -1e-4
    knees = np.linalg.norm(matrix_to_axis_angle(m.pose[:, [4, 5]]), axis=-1)
    assert knees.max() <= KNEE_LIMITS[1] + 1e-6


@pytest.mark.parametrize("kind", ["walk", "run", "jumping_jacks", "lunge", "mixed", *LOCOMOTION_KINDS])
def test_contact_labels_agree_with_the_generators_schedule(motions, kind):
    m = motions[kind]
    labels = contact_labels(m.joints()).astype(bool)
    # a label compares a frame with the one before, so a foot counts as planted once it was planted
    # on both (the landing frame itself still moved; frame 0 is always 0 in the release)
    planted = np.zeros_like(m.contact)
    planted[1:] = m.contact[1:] & m.contact[:-1]
    assert labels[planted].mean() > 0.99
    # stepping in place, a lifted foot slows below the label's 8 mm a frame near the top of its swing
    assert (labels[1:] == m.contact[1:]).mean() > (0.8 if kind == "march" else 0.9)


def test_runs_have_flight_phases_and_walks_do_not(motions):
    walk, run = motions["walk"], motions["run"]
    assert not (~walk.contact.any(axis=1)).any()
    assert (~run.contact.any(axis=1)).mean() > 0.05


def test_walking_speed_and_heading_are_randomised_per_seed():
    speeds, headings = [], []
    for seed in range(4):
        m = generate("walk", 15.0, seed)
        step = np.linalg.norm(np.diff(m.tran[:, [0, 2]], axis=0), axis=1) * FPS
        speeds.append(np.percentile(step, 90))
        headings.append(float(m.pose[0, 0, 0, 2]))
    assert 0.5 < min(speeds) and max(speeds) < 2.2
    assert np.ptp(speeds) > 0.1 and np.ptp(headings) > 0.1


def test_body_height_scales_the_skeleton():
    tall, short = scaled_skeleton(1.95), scaled_skeleton(1.55)
    np.testing.assert_allclose(tall.rest_joints * 1.55, short.rest_joints * 1.95, atol=1e-5)
    span = lambda s: s.rest_joints[15, 1] - s.rest_joints[10, 1]  # noqa: E731 (head to foot)
    assert span(tall) / span(default_skeleton()) == pytest.approx(1.95 / 1.75, rel=1e-5)
    m = generate("walk", 6.0, 2, skeleton=tall)
    assert m.skeleton.same_as(tall)


def test_noise_model_keeps_absent_sites_zero_and_upsamples_earbuds():
    m = generate("walk", 8.0, 4)
    imu = synthesize(m.pose, m.tran, m.skeleton)["imu"] * site_mask(COMBOS["lw_rp_h"])
    quiet = NoiseModel(acc_bias_std=0.0, acc_noise_std=0.0, heading_drift_std=0.0, orientation_noise_std=0.0,
                       earbud_hz=25.0)
    out = apply_noise(imu, np.random.default_rng(1), quiet)
    absent = ~site_mask(COMBOS["lw_rp_h"])
    assert np.all(out[:, absent] == 0)
    head_acc = slice(12, 15)
    np.testing.assert_allclose(out[:, :12], imu[:, :12], atol=1e-6)  # other sites untouched
    assert not np.allclose(out[:, head_acc], imu[:, head_acc])  # 25 Hz resampling changes the head channel
    noisy = apply_noise(imu, np.random.default_rng(1), NoiseModel())
    assert np.all(noisy[:, absent] == 0)
    rot = noisy[:, 15:].reshape(-1, 5, 3, 3)[:, [0, 3, 4]]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-4)
    assert 0.001 < np.abs(noisy - imu).mean() < 0.05


def test_cli_synth_motion_then_synth_imu(mpx, tmp_path):
    motion, out, skel = tmp_path / "m.npz", tmp_path / "o.npz", tmp_path / "s.json"
    assert mpx("synth-motion", "--kind", "walk", "--seconds", "5", "--seed", "3", "--height", "1.8",
               "--skeleton-out", skel, "--out", motion) == 0
    with np.load(motion) as data:
        assert data["poses"].shape[1] == 72 and float(data["mocap_framerate"]) == 30.0
        frames = data["poses"].shape[0]
    assert mpx("synth-imu", motion, "--skeleton", skel, "--out", out) == 0
    with np.load(out) as data:
        assert data["imu"].shape == (frames, 60) and data["pose"].shape == (frames, 24, 3, 3)
        assert data["joints"].shape == (frames, 24, 3) and data["tran"].shape == (frames, 3)
        assert data["contact"].shape == (frames, 2)
        assert np.all(np.abs(data["imu"][:, 15:]).reshape(frames, 5, 9).sum(-1) > 0)  # all five sites present
        assert data["joints"][..., 1].min() > -1e-4  # skeleton round-trip: feet on the floor
    json.loads(skel.read_text())


def test_cli_synth_bad_input_is_one_line_exit_2(mpx, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=np.zeros((10, 50)), trans=np.zeros((10, 3)), mocap_framerate=30.0)
    assert mpx("synth-imu", bad, "--out", tmp_path / "o.npz") == 2
    err = capsys.readouterr().err
    assert "poses" in err and "156" in err and len(err.strip().splitlines()) == 1
    assert mpx("synth-motion", "--kind", "moonwalk", "--out", tmp_path / "m.npz") == 2


def _horizontal_speed(m, window_s=0.5):
    """Pelvis speed over the ground (m/s), averaged over `window_s` so the gait's sway does not count."""
    k = int(window_s * FPS)
    return np.linalg.norm(m.tran[k:, [0, 2]] - m.tran[:-k, [0, 2]], axis=1) / window_s


def _heading(m):
    """Unwrapped yaw of the pelvis (rad): where its forward (+z) axis points over the ground."""
    root = m.pose[:, 0].astype(np.float64)
    return np.unwrap(np.arctan2(root[:, 0, 2], root[:, 2, 2]))


def _turned(m):
    """Total heading change (rad), the gait's yaw wobble averaged out over 1 s windows."""
    heading = np.convolve(_heading(m), np.ones(FPS) / FPS, mode="valid")
    return np.abs(np.diff(heading)).sum()


def _facing_displacement(m):
    """Net pelvis displacement over the ground, split along and across the initial facing (m)."""
    yaw = _heading(m)[0]
    d = m.tran[-1, [0, 2]] - m.tran[0, [0, 2]]
    return d @ np.array([np.sin(yaw), np.cos(yaw)]), d @ np.array([np.cos(yaw), -np.sin(yaw)])


def test_varied_walks_change_pace_and_stop_within_a_clip():
    for seed in (1, 2, 3):
        m = generate("walk_varied", 30.0, seed)
        speed = _horizontal_speed(m)
        walking = np.array([k == "walk_varied" for k in m.kinds[:len(speed)]])
        moving = speed[walking & (speed > 0.1)]
        assert np.percentile(moving, 90) > 2.0 * np.percentile(moving, 10)  # slow and fast stretches
        assert speed.max() < 2.6
        # a stop between two legs: standing still for a while in the middle of the clip
        middle = np.array(["idle" == k for k in m.kinds[:len(speed)]]) & (np.arange(len(speed)) > 3 * FPS)
        assert (speed[middle] < 0.05).sum() > 0.3 * FPS


def test_turn_clips_change_heading_by_at_least_a_right_angle():
    for seed in (1, 2, 3):
        assert _turned(generate("turn", 15.0, seed)) > np.radians(100)
    assert _turned(generate("backward", 15.0, 1)) < np.radians(60)  # the measure ignores the gait's wobble


def test_marching_steps_in_place():
    m = generate("march", 10.0, 3)
    excursion = np.linalg.norm(m.tran[:, [0, 2]] - m.tran[0, [0, 2]], axis=1).max()
    assert excursion < 0.1
    joints = m.joints()
    for s, foot in enumerate((LEFT_FOOT, RIGHT_FOOT)):
        assert (~m.contact[:, s]).mean() > 0.15  # each foot leaves the floor
        assert joints[:, foot, 1].max() > 0.03


def test_backward_and_side_steps_travel_where_they_say():
    for seed in (1, 2):
        along, across = _facing_displacement(generate("backward", 12.0, seed))
        assert along < -1.0 and abs(across) < 0.3 * abs(along)
        along, across = _facing_displacement(generate("sidestep", 12.0, seed))
        assert abs(across) > 0.8 and abs(along) < 0.3 * abs(across)


def test_stairs_go_up_whole_steps_and_come_back_down():
    m = generate("stairs", 16.0, 2)
    feet = m.joints()[:, [LEFT_FOOT, RIGHT_FOOT], 1][m.contact]
    levels = np.unique(np.round(feet, 3))
    riser = levels[levels > 0.05].min()
    assert 0.1 < riser < 0.2 and len(levels) >= 3
    np.testing.assert_allclose(levels / riser, np.round(levels / riser), atol=0.02)  # whole steps only
    assert m.tran[:, 1].max() - m.tran[0, 1] > 2 * riser
    assert abs(m.tran[-1, 1] - m.tran[0, 1]) < 0.01  # back on the floor


def test_crouch_walk_lowers_the_pelvis():
    walk, crouch = generate("walk", 12.0, 4), generate("crouch_walk", 12.0, 4)
    assert np.median(crouch.tran[:, 1]) < np.median(walk.tran[:, 1]) - 0.08


@pytest.mark.parametrize("kind, seconds, seed", [("mixed", 15.0, 5)] + [(k, 10.0, 7) for k in LOCOMOTION_KINDS])
def test_motion_is_deterministic_per_seed(kind, seconds, seed):
    a, b, c = (generate(kind, seconds, s) for s in (seed, seed, seed + 1))
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.tran, b.tran)
    for got, other in ((a.pose, c.pose), (a.tran, c.tran)):
        assert got.shape != other.shape or not np.allclose(got, other)


def test_held_out_kinds_are_in_no_training_set():
    from mobileposer_export.training.train import KIND_SETS as TRAIN_SETS
    from mobileposer_export.validation.evaluation import KIND_SETS as EVAL_SETS

    trained = {k for kinds in TRAIN_SETS.values() for k in kinds}
    assert set(EVAL_SETS["novel"]) and not set(EVAL_SETS["novel"]) & trained
    assert set(EVAL_SETS["novel"]) <= set(KINDS)
