"""Pose-space comparison: known perturbations give known differences; budgets pass and fail."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from reference_runtime.comparator.budgets import budget_section, check_budgets, load_budgets
from reference_runtime.comparator.comparison import (
    pose_differences, summarize, tensor_errors, translation_drift_per_10s,
)
from reference_runtime.errors import InputError
from reference_runtime.body.rotations import axis_angle_to_matrix
from reference_runtime.body.skeleton import default_skeleton

# Feet often off the ground, so translation leans on the velocity head (on a walk it barely does)
SEQUENCES = [GOLDEN_DIR / "sequences" / f"{name}.npz" for name in ("run_rp_h", "jumping_jacks_lw_lp_h")]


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
    from reference_runtime.body.rotations import forward_kinematics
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


def test_jitter_of_a_cubic_translation_is_its_third_derivative():
    """pose_differences' jitter_a / jitter_b are metrics.jitter of the world joints, 0 when too short."""
    t = np.arange(100) / 30.0
    a = {"pose": np.broadcast_to(np.eye(3), (100, 24, 3, 3)), "joints": np.zeros((100, 24, 3)),
         "tran": np.stack([2.0 * t ** 3, 0 * t, 0 * t], 1), "contact_logits": np.zeros((100, 2))}
    b = {**a, "tran": 2 * a["tran"]}  # third derivative 12 and 24 m/s^3 at every joint
    d = pose_differences(a, b, default_skeleton())
    assert d["jitter_a"] == pytest.approx(12.0, rel=1e-6) and d["jitter_b"] == pytest.approx(24.0, rel=1e-6)
    short = {k: v[:3] for k, v in a.items()}
    assert pose_differences(short, short, default_skeleton())["jitter_a"] == 0.0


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
    # no limit, an infinite or NaN one, or a bool (an int to Python) would let anything pass
    for text in ("[accuracy.int8]\n", "[accuracy]\n[accuracy.int8]\nmean_angle_deg_max = 1.5\n",
                 "[accuracy.int8]\nmean_angle_deg_max = inf\n", "[accuracy.int8]\nmean_angle_deg_max = nan\n",
                 "[accuracy.int8]\nmean_angle_deg_max = true\n",
                 # limits on one side's figures judge nothing of B against A (such a section passed any B)
                 "[accuracy.int8]\nframes_min = 30\njitter_a_max = 1e30\n", "[accuracy.int8]\njitter_b_max = 1e30\n",
                 # a lower limit on an error, or an upper one on an agreement, limits nothing (a section
                 # of them passed a graph with NaN frames and its translation 27 cm off)
                 "[accuracy.int8]\nmean_angle_deg_min = 0.0\ntran_max_abs_min = 0.0\n",
                 "[accuracy.int8]\ncontact_agreement_max = 1.0\n"):
        path.write_text(text)
        section = "accuracy" if text.startswith("[accuracy]") else "accuracy.int8"
        with pytest.raises(InputError):
            budget_section(load_budgets(path), section, path)


@pytest.fixture(scope="module")
def demo_exports(tmp_path_factory):
    """The demo checkpoint's stream fp32 graph exported twice, into two directories."""
    from mobileposer_export.model.checkpoints import load_checkpoint
    from mobileposer_export.defaults import resolve_skeleton_for
    from mobileposer_export.export.pipeline import export_artifacts

    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    root = tmp_path_factory.mktemp("compare")
    for name in ("a", "b"):
        export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), root / name, modes=("stream",),
                         formats=("onnx",), progress=False)
    return root / "a", root / "b"


def compare_cli(a, b, *options, budget=True, sequences=SEQUENCES) -> tuple[int, dict | str]:
    """`mpx compare A B` on `sequences` (against golden/budgets.toml unless budget=False): (exit code, the
    JSON report, or on exit 2 the error line)."""
    sequences = [arg for seq in sequences for arg in ("--sequences", str(seq))]
    budgets = ["--budget", str(GOLDEN_DIR / "budgets.toml")] if budget else []
    proc = subprocess.run([sys.executable, "-m", "mobileposer_export", "compare", str(a), str(b), *sequences,
                           *budgets, *options, "--json"], capture_output=True, text=True,
                          timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1"})  # torch threads spin on a busy machine
    assert "Traceback" not in proc.stderr and proc.returncode in (0, 1, 2), proc.stderr
    if proc.returncode == 2:
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        return 2, proc.stderr.strip()
    return proc.returncode, json.loads(proc.stdout)


def verdicts(report: dict) -> dict[str, bool]:
    return {c["metric"]: c["passed"] for c in report["budget"]["checks"]}


def test_torch_and_its_onnx_export_agree_within_the_fp32_budget(demo_exports):
    """Two implementations of one checkpoint (eager torch, the exported step graph in onnxruntime)."""
    a, _ = demo_exports
    code, report = compare_cli(f"torch:{DEMO_CHECKPOINT}", f"{a / 'manifest.json'}#stream_fp32.onnx")
    assert code == 0 and report["passed"] and report["budget"]["section"] == "accuracy.fp32", report["budget"]
    assert set(report["by_combo"]) == {"rp_h", "lw_lp_h"} and report["overall"]["frames"] == 240
    # not one computation twice: float rounding differs somewhere between torch and onnxruntime
    assert max(e["max_abs"] for e in report["tensor"].values()) > 0


def test_a_separately_exported_artifact_gives_the_same_outputs(demo_exports):
    a, b = demo_exports
    code, report = compare_cli(f"{a / 'manifest.json'}#stream_fp32.onnx", b / "stream_fp32.onnx", budget=False)
    assert code == 0 and report["passed"]
    assert all(e["max_abs"] == 0 for e in report["tensor"].values()), report["tensor"]


def test_a_budget_verdict_needs_an_fp32_reference_other_than_b_and_b_s_own_section(demo_exports, tmp_path):
    """Budgets are B's drift from an fp32 reference: B against itself (or its byte-identical twin) drifts
    by nothing, an int8 A moves the reference, and another precision's section is looser; each was a pass."""
    from mobileposer_export.quantize.onnx_quant import quantize_int8_dynamic

    a, b = demo_exports
    int8 = quantize_int8_dynamic(a / "stream_fp32.onnx", tmp_path / "stream_int8.onnx")
    code, error = compare_cli(a / "stream_fp32.onnx", b / "stream_fp32.onnx")
    assert code == 2 and "same model as A" in error
    code, error = compare_cli(int8, int8)
    assert code == 2 and "measures int8" in error
    code, error = compare_cli(a / "stream_fp32.onnx", int8, "--budget-section", "accuracy.coreml-p4")
    assert code == 2 and "accuracy.int8" in error and "--budget-section" in error


def test_a_budget_verdict_needs_a_second_of_every_sequence(demo_exports, tmp_path):
    """A graph with a broken velocity head fails its budget on a whole sequence, but met every budget on
    that sequence's first frame (exit 0): one frame has no drift and no jitter to measure. Now refused
    under 30 frames (1 s); without --budget such a comparison is still reported."""
    import onnx

    a, _ = demo_exports
    model = onnx.load(str(a / "stream_fp32.onnx"))
    init = next(i for i in model.graph.initializer if i.name == "velocity_net.linear2.weight")
    init.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(init) * np.float32(3), init.name))
    perturbed = tmp_path / "perturbed.onnx"
    onnx.save(model, str(perturbed))
    golden = dict(np.load(SEQUENCES[0]))
    for frames in (1, 29, 30):
        np.savez(tmp_path / f"first{frames}.npz", **{k: v[:frames] if v.shape[:1] == golden["imu"].shape[:1] else v
                                                     for k, v in golden.items()})
    code, report = compare_cli(a / "stream_fp32.onnx", perturbed, sequences=SEQUENCES[:1])
    assert code == 1 and not verdicts(report)["tran_max_abs"]
    for sequences in ([tmp_path / "first1.npz"], [SEQUENCES[1], tmp_path / "first29.npz"]):
        code, error = compare_cli(a / "stream_fp32.onnx", perturbed, sequences=sequences)
        frames = 1 if len(sequences) == 1 else 29
        assert code == 2 and f"first{frames}.npz" in error and "imu" in error and "30 frames" in error, error
    code, report = compare_cli(a / "stream_fp32.onnx", perturbed, sequences=[tmp_path / "first30.npz"])
    assert code in (0, 1) and report["overall"]["frames"] == 30 and report["budget"]["checks"]
    code, report = compare_cli(a / "stream_fp32.onnx", perturbed, budget=False, sequences=[tmp_path / "first1.npz"])
    assert code == 0 and report["overall"]["frames"] == 1


@pytest.mark.parametrize("weight, fails, holds", [
    ("velocity_net.linear2.weight", {"tran_max_abs"}, {"pose_max_abs", "joints_max_abs", "contact_logits_max_abs", "mean_angle_deg"}),
    ("contact_net.linear2.weight", {"contact_logits_max_abs"}, {"pose_max_abs", "joints_max_abs", "mean_angle_deg"}),
    ("pose_net.linear2.weight", {"pose_max_abs", "mean_angle_deg"}, {"joints_max_abs", "tran_max_abs", "contact_logits_max_abs"}),
])
def test_a_perturbed_head_fails_its_own_metrics_only(demo_exports, tmp_path, weight, fails, holds):
    import onnx

    a, _ = demo_exports
    model = onnx.load(str(a / "stream_fp32.onnx"))
    init = next(i for i in model.graph.initializer if i.name == weight)
    values = onnx.numpy_helper.to_array(init).copy()
    values += np.random.default_rng(3).normal(scale=0.05, size=values.shape).astype(np.float32)
    init.CopyFrom(onnx.numpy_helper.from_array(values, init.name))
    perturbed = tmp_path / "perturbed.onnx"
    onnx.save(model, str(perturbed))
    code, report = compare_cli(a / "stream_fp32.onnx", perturbed)
    assert code == 1 and not report["passed"]
    checks = verdicts(report)
    assert {m for m in fails if not checks[m]} == fails, checks
    assert {m for m in holds if checks[m]} == holds, checks
