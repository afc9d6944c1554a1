"""Pose-space comparison: known perturbations give known differences; budgets pass and fail."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mobileposer_export.budgets import budget_section, check_budgets, load_budgets
from reference_runtime.comparison import (
    jitter, pose_differences, summarize, tensor_errors, translation_drift_per_10s,
)
from reference_runtime.errors import InputError
from reference_runtime.rotations import axis_angle_to_matrix
from reference_runtime.skeleton import default_skeleton


def outputs(frames=90, seed=0):
    rng = np.random.default_rng(seed)
    pose = axis_angle_to_matrix(rng.normal(scale=0.3, size=(frames, 24, 3)))
    t = np.arange(frames)[:, None] / 30.0
    return {"pose": pose, "joints": rng.normal(size=(frames, 24, 3)),
            "tran": np.concatenate([1.2 * t, 0 * t, 0.1 * t], 1), "contact_logits": rng.normal(size=(frames, 2)),
            "frame_index": np.arange(frames)}


def test_identical_outputs_have_zero_difference():
    a = outputs()
    d = pose_differences(a, a, default_skeleton())
    assert d["angle_deg"].max() < 1e-6 and d["position_cm"].max() < 1e-9
    s = summarize([d])
    assert s["contact_agreement"] == 1.0 and s["tran_drift_cm_per_10s"] == 0.0
    assert all(e["max_abs"] == 0 for e in tensor_errors(a, a).values())


def test_root_rotation_error_shows_at_every_joint_in_degrees():
    a = outputs()
    b = {**a, "pose": a["pose"].copy()}
    tilt = axis_angle_to_matrix(np.array([0.0, np.radians(10.0), 0.0]))
    b["pose"][:, 0] = tilt @ a["pose"][:, 0]
    d = pose_differences(a, b, default_skeleton())
    np.testing.assert_allclose(d["angle_deg"], 10.0, atol=1e-6)  # global rotations all turn by 10 deg
    # root-aligned positions rotate by 10 deg about the root: |p| * 2 sin(5 deg)
    sk = default_skeleton()
    from reference_runtime.rotations import forward_kinematics
    _, pos = forward_kinematics(a["pose"], sk.rest_joints)
    expected = np.linalg.norm(pos[..., [0, 2]], axis=-1) * 2 * np.sin(np.radians(5)) * 100
    np.testing.assert_allclose(d["position_cm"], expected, atol=1e-6)


def test_translation_drift_and_contact_agreement():
    a = outputs(frames=601)
    b = {**a, "tran": a["tran"] + np.linspace(0, 0.2, 601)[:, None] * [1.0, 0, 0]}  # 20 cm over 20 s
    assert translation_drift_per_10s(a["tran"], b["tran"]) == pytest.approx(10.0, rel=1e-6)
    short = translation_drift_per_10s(a["tran"][:31], b["tran"][:31])  # 1 s -> scaled to 10 s
    assert short == pytest.approx(0.2 / 600 * 30 * 100 * 10, rel=1e-6)
    b["contact_logits"] = a["contact_logits"].copy()
    b["contact_logits"][:60, 0] *= -1
    s = summarize([pose_differences(a, b, default_skeleton())])
    assert s["contact_agreement"] == pytest.approx(1 - 60 / (601 * 2))


def test_jitter_of_a_cubic_is_its_third_derivative():
    t = np.arange(100) / 30.0
    positions = np.zeros((100, 24, 3))
    positions[..., 0] = (2.0 * t ** 3)[:, None]  # third derivative 12 m/s^3
    assert jitter(positions, 30) == pytest.approx(12.0, rel=1e-6)


def test_budgets(tmp_path):
    path = tmp_path / "b.toml"
    path.write_text("[accuracy.int8]\nmean_angle_deg_max = 1.5\ncontact_agreement_min = 0.99\n")
    limits = budget_section(load_budgets(path), "accuracy.int8", path)
    checks = check_budgets(limits, {"mean_angle_deg": 1.2, "contact_agreement": 0.98})
    assert [c.passed for c in checks] == [True, False]
    with pytest.raises(InputError, match="no such budget section"):
        budget_section(load_budgets(path), "accuracy.fp16", path)
    path.write_text("[accuracy.int8]\nmean_angle_deg = 1.5\n")
    with pytest.raises(InputError, match="_max or _min"):
        budget_section(load_budgets(path), "accuracy.int8", path)


def test_compare_cli_torch_vs_torch_passes_budget(tmp_path, release_dir):
    from test_foundation import plausible_imu
    seq = tmp_path / "walk.npz"
    np.savez(seq, imu=plausible_imu(80, seed=3, combo="rp_h"), kind=np.array("walk"))
    budget = tmp_path / "b.toml"
    budget.write_text("[accuracy.fp32]\nmean_angle_deg_max = 1e-3\ncontact_agreement_min = 1.0\n"
                      "pose_max_abs_max = 1e-9\ncontact_logits_mean_abs_max = 1e-9\n")  # tensor figures count too
    ckpt = f"torch:{release_dir / 'release_layout_seed1234.pt'}"
    proc = subprocess.run([sys.executable, "-m", "mobileposer_export", "compare", ckpt, ckpt, "--sequences", str(seq),
                           "--budget", str(budget), "--json"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    import json
    report = json.loads(proc.stdout)
    assert report["passed"] and report["by_combo"].keys() == {"rp_h"} and report["by_kind"].keys() == {"walk"}
    assert {c["metric"]: c["measured"] for c in report["budget"]["checks"]}["pose_max_abs"] == 0.0
    budget.write_text("[accuracy.fp32]\ncontact_agreement_min = 1.01\n")
    proc = subprocess.run([sys.executable, "-m", "mobileposer_export", "compare", ckpt, ckpt, "--sequences", str(seq),
                           "--budget", str(budget)], capture_output=True, text=True)
    assert proc.returncode == 1 and "FAIL" in proc.stdout
