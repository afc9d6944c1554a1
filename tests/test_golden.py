"""Golden suite: fresh exports of the demo checkpoint against golden/expected and golden/budgets.toml,
stale-golden detection, deterministic regeneration, and the one 60 Hz latency gate."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import onnx
import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from reference_runtime.errors import InputError

if not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file():
    pytest.skip("needs golden/MANIFEST.json and golden/checkpoints/demo.pt (mpx golden generate)", allow_module_level=True)

from mobileposer_export.checkpoints import load_checkpoint  # noqa: E402
from mobileposer_export.defaults import resolve_skeleton_for  # noqa: E402
from mobileposer_export.export.pipeline import export_artifacts  # noqa: E402
from mobileposer_export.golden import check_manifest, verify_artifact, write_files  # noqa: E402

PLAN = GOLDEN_DIR / "plans" / "demo_stream_mixed.json"
# Core ML, like ONNX, on every golden sequence (None: all); the interpreter runs ~20 ms a frame.
COREML_SEQUENCES = None


@pytest.fixture(scope="module")
def demo():
    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    return checkpoint, resolve_skeleton_for(checkpoint)


@pytest.fixture(scope="module")
def exports(tmp_path_factory, demo):
    checkpoint, skeleton = demo
    root = tmp_path_factory.mktemp("golden")
    both = root / "both"
    export_artifacts(checkpoint, skeleton, both, formats=("onnx", "coreml"), precisions=("fp32",), progress=False)
    quantized = root / "quantized"
    export_artifacts(checkpoint, skeleton, quantized, modes=("stream",), formats=("onnx", "coreml"),
                     precisions=("fp16", "int8", "int8-static", "mixed"), plan_path=PLAN, progress=False)
    return both, quantized


def test_manifest_matches_every_golden_file():
    manifest = check_manifest()
    assert manifest["checkpoint"]["sha256"] == load_checkpoint(DEMO_CHECKPOINT).sha256
    assert len(manifest["sequences"]) >= 12 and any("recording" in s for s in manifest["sequences"])
    combos = {s["combo"] for s in manifest["sequences"]}
    assert {len(c.split("_")) for c in combos} == {1, 2, 3}


ONNX_ARTIFACTS = ["both/stream_fp32.onnx", "both/compat_fp32.onnx", "both/stream_fp32.ort",
                  "quantized/stream_fp16.onnx", "quantized/stream_int8.onnx", "quantized/stream_int8-static.onnx",
                  "quantized/stream_mixed.onnx"]
COREML_ARTIFACTS = ["both/stream_fp32_ios17.mlpackage", "both/stream_fp32_ios18.mlpackage",
                    "both/compat_fp32_ios18.mlpackage", "quantized/stream_fp16_ios18.mlpackage",
                    "quantized/stream_coreml-w8_ios17.mlpackage", "quantized/stream_mixed_ios18.mlpackage"]


def _resolve(exports, rel):
    both, quantized = exports
    return (both if rel.startswith("both/") else quantized) / rel.split("/", 1)[1]


def _report_text(report):
    return "; ".join(f"{c['metric']}={c['measured']:.4g} ({c['kind']} {c['limit']:g})" for c in report["checks"])


@pytest.mark.parametrize("rel", ONNX_ARTIFACTS)
def test_onnx_artifacts_meet_golden_budgets(exports, rel):
    report = verify_artifact(_resolve(exports, rel))
    assert report["passed"], _report_text(report)


@pytest.mark.parametrize("rel", COREML_ARTIFACTS)
def test_coreml_artifacts_meet_golden_budgets(exports, rel):
    report = verify_artifact(_resolve(exports, rel), sequences=COREML_SEQUENCES)
    assert report["passed"], _report_text(report)


def test_fp32_with_physics_meets_its_budget(exports):
    report = verify_artifact(_resolve(exports, "both/stream_fp32.onnx"), physics=True,
                             sequences=["walk_lw_rp_h", "run_rp_h", "sit_stand_lp_h"])
    assert report["budget_section"] == "accuracy.fp32-physics"
    assert report["passed"], _report_text(report)


def _mpx(*args):
    return subprocess.run([sys.executable, "-m", "mobileposer_export", *map(str, args)], capture_output=True, text=True)


def test_cli_verify_passes_then_a_perturbed_artifact_fails_on_the_right_row(exports, tmp_path):
    fp32 = _resolve(exports, "both/stream_fp32.onnx")
    proc = _mpx("golden", "verify", fp32, "--sequences", "walk_lw_rp_h,idle_lp", "--json")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr
    assert json.loads(proc.stdout)["passed"]
    model = onnx.load(str(fp32))
    weight = next(i for i in model.graph.initializer if i.name == "pose_net.linear2.weight")
    values = onnx.numpy_helper.to_array(weight).copy()
    values += np.random.default_rng(0).normal(scale=2e-3, size=values.shape).astype(np.float32)
    weight.CopyFrom(onnx.numpy_helper.from_array(values, weight.name))
    perturbed = tmp_path / "perturbed.onnx"
    onnx.save(model, str(perturbed))
    proc = _mpx("golden", "verify", perturbed, "--sequences", "walk_lw_rp_h,idle_lp", "--json")
    assert proc.returncode == 1
    checks = {c["metric"]: c for c in json.loads(proc.stdout)["reports"][0]["checks"]}
    assert not checks["pose_max_abs"]["passed"] and not checks["mean_angle_deg"]["passed"]
    assert checks["joints_max_abs"]["passed"] and checks["contact_logits_max_abs"]["passed"]  # only the pose head moved
    table = _mpx("golden", "verify", perturbed, "--sequences", "walk_lw_rp_h").stdout
    assert "pose_max_abs" in table and "FAIL" in table


def test_edited_golden_file_is_reported_stale(tmp_path, exports):
    copy = tmp_path / "golden"
    shutil.copytree(GOLDEN_DIR, copy, ignore=shutil.ignore_patterns("checkpoints"))
    target = copy / "expected" / "walk_lw_rp_h_stream.npz"
    with np.load(target) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["tran"][10, 0] += 0.01
    np.savez(target, **arrays)
    with pytest.raises(InputError, match="stale golden files: expected/walk_lw_rp_h_stream.npz"):
        check_manifest(copy)
    proc = _mpx("golden", "verify", _resolve(exports, "both/stream_fp32.onnx"), "--golden", copy)
    assert proc.returncode == 2 and "stale" in proc.stderr and "Traceback" not in proc.stderr


def test_regeneration_reproduces_the_golden_bytes(tmp_path, demo):
    from mobileposer_export.checkpoints import file_sha256

    checkpoint, _ = demo
    manifest = check_manifest()
    written = write_files(tmp_path, checkpoint, names=["squat_rp", "raw_walk_lw_rp_h"])
    assert len(written) == 2 * 5 + 1
    for path in written:
        rel = path.relative_to(tmp_path).as_posix()
        assert file_sha256(path) == manifest["files"][rel], f"{rel} differs from the committed golden file"


def test_latency_gate_int8_stream_with_physics_fits_60hz(exports):
    """The one timed test: p99 < 16.67 ms on one thread (the budget itself, generous on purpose)."""
    from reference_runtime.runner import Runner
    from mobileposer_export.compare import load_sequence

    runner = Runner(_resolve(exports, "quantized/stream_int8.onnx"), threads=1, physics=True)
    imu = np.concatenate([load_sequence(GOLDEN_DIR / "sequences" / f"{n}.npz").imu
                          for n in ("walk_lw_rp_h", "run_rp_h", "box_lw_lp")])
    runner.reset()
    totals = np.array([runner.step(frame).timings["total"] for frame in imu])[30:] * 1000
    assert np.percentile(totals, 99) < 1000 / 60, f"p99 {np.percentile(totals, 99):.2f} ms"
