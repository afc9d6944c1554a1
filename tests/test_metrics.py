"""Metrics on small cases whose answers follow by hand."""

from __future__ import annotations

import numpy as np
import pytest

from reference_runtime.comparator import metrics
from reference_runtime.body.rotations import axis_angle_to_matrix


def _identity(t, j=24):
    return np.broadcast_to(np.eye(3), (t, j, 3, 3)).copy()


def test_mpjre_of_a_quarter_turn_is_90_degrees():
    truth = _identity(5)
    est = truth.copy()
    est[:] = axis_angle_to_matrix(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * np.pi / 2)
    assert metrics.mpjre(est, truth) == pytest.approx(90.0, abs=1e-6)
    # a quarter turn on half the joints averages to 45 degrees; on a chosen subset it is what that subset has
    half = truth.copy()
    half[:, :12] = est[:, :12]
    assert metrics.mpjre(half, truth) == pytest.approx(45.0, abs=1e-6)
    assert metrics.mpjre(half, truth, joints=range(12, 24)) == pytest.approx(0.0, abs=1e-6)


def test_mpjpe_is_root_aligned_and_in_cm():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(6, 24, 3))
    shifted = truth + np.array([1.0, -2.0, 0.5])  # moving the whole body changes nothing
    assert metrics.mpjpe(shifted, truth) == pytest.approx(0.0, abs=1e-9)
    offset = truth.copy()
    offset[:, 1:] += np.array([0.03, 0.04, 0.0])  # every non-root joint 5 cm off
    assert metrics.mpjpe(offset, truth) == pytest.approx(5.0 * 23 / 24)
    assert metrics.mpjpe(offset, truth, joints=range(1, 24)) == pytest.approx(5.0)


def test_mpjve_aligns_by_the_given_roots():
    rng = np.random.default_rng(2)
    verts = rng.normal(size=(4, 50, 3))
    root = rng.normal(size=(4, 3))
    est = verts + np.array([0.0, 0.0, 0.02]) + 1.0
    assert metrics.mpjve(est, verts, root + 1.0, root) == pytest.approx(2.0)


def test_jitter_of_a_cubic_is_six_times_its_leading_coefficient():
    fps = 60.0
    t = np.arange(40) / fps
    c = np.array([0.5, -1.0, 2.0])
    pos = (t[:, None, None] ** 3) * c + 0.3 * t[:, None, None] ** 2  # the quadratic part has no jerk
    pos = np.repeat(pos, 3, axis=1)
    assert metrics.jitter(pos, fps) == pytest.approx(6 * np.linalg.norm(c), rel=1e-6)
    with pytest.raises(ValueError):
        metrics.jitter(pos[:3], fps)


def test_root_translation_error_of_a_constant_drift():
    fps = 30.0
    t = np.arange(100) / fps
    truth = np.stack([np.sin(t), 0.1 * t, t], axis=1)
    drift = np.array([0.3, 0.0, 0.4])  # 0.5 m/s drift: every 1 s window is 50 cm off
    assert metrics.root_translation_error(truth + t[:, None] * drift, truth, fps) == pytest.approx(50.0)
    with pytest.raises(ValueError):
        metrics.root_translation_error(truth[:30], truth[:30], fps)


def test_foot_skating_counts_only_planted_frames():
    n = 10
    pos = np.zeros((n, 24, 3))
    pos[:, 10, 0] = 0.01 * np.arange(n)          # left foot slides 1 cm per frame
    pos[:, 10, 1] = 0.5 * np.arange(n)           # vertical motion is not skating
    pos[:, 11, 2] = 0.2 * np.arange(n)           # right foot moves fast, but it is in the air
    contact = np.zeros((n, 2), dtype=bool)
    contact[:, 0] = True
    assert metrics.foot_skating(pos, contact) == pytest.approx(1.0)
    # labels from the true motion: a foot that stays put is planted
    truth = np.zeros((n, 24, 3))
    truth[:, 11, 2] = 0.2 * np.arange(n)
    assert metrics.foot_skating(pos, positions_true=truth) == pytest.approx(1.0)
    assert metrics.foot_skating(pos, np.zeros((n, 2), dtype=bool)) == 0.0


def test_floor_penetration_is_the_mean_depth_of_the_lowest_point():
    pos = np.zeros((4, 24, 3))
    pos[..., 1] = 0.5
    pos[0, 3, 1] = -0.02   # 2 cm below a floor at 0
    pos[1, 5, 1] = -0.04
    pos[1, 6, 1] = -0.01   # only the lowest point counts
    assert metrics.floor_penetration(pos, 0.0) == pytest.approx((2.0 + 4.0) / 4)
    assert metrics.floor_penetration(pos, -1.0) == 0.0


def test_shape_mismatches_are_errors():
    with pytest.raises(ValueError):
        metrics.mpjpe(np.zeros((3, 24, 3)), np.zeros((4, 24, 3)))
    with pytest.raises(ValueError):
        metrics.mpjre(np.zeros((3, 24, 3)), np.zeros((3, 24, 3)))
