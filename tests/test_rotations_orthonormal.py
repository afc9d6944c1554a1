"""Every artifact's pose output is a rotation: R^T R = I and det R = 1, to 1e-5, at every precision.

The 6D -> matrix decode (Gram-Schmidt, cross product) and the parent^T @ child products after it must
run in float32 even where the networks run in fp16: rounded to fp16 a matrix's columns are off by
~1e-3, which a consumer's arccos((trace - 1) / 2) turns into tenths of a degree.
"""

from __future__ import annotations

import numpy as np
import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR

if not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file():
    pytest.skip("needs golden/MANIFEST.json and golden/checkpoints/demo.pt (mpx golden generate)", allow_module_level=True)

from mobileposer_export.backends import backend_for_artifact, make_backend  # noqa: E402
from mobileposer_export.model.checkpoints import load_checkpoint  # noqa: E402
from mobileposer_export.validation.compare import load_sequence  # noqa: E402
from mobileposer_export.defaults import resolve_skeleton_for  # noqa: E402
from mobileposer_export.export.pipeline import export_artifacts  # noqa: E402

FRAMES = 40  # orthonormality is per frame; the golden suite covers accuracy over whole sequences
TOLERANCE = 1e-5
ARTIFACTS = ["stream_fp32.onnx", "stream_fp16.onnx", "stream_int8.onnx", "stream_int8-static.onnx",
             "stream_mixed.onnx", "stream_fp32_ios17.mlpackage", "stream_fp16_ios17.mlpackage",
             "stream_fp16_ios18.mlpackage", "stream_mixed_ios17.mlpackage", "stream_coreml-w8_ios17.mlpackage"]


INCREMENTAL_ARTIFACTS = [f"incremental_{p}.onnx" for p in ("fp32", "fp16", "int8", "int8-static", "mixed")]


@pytest.fixture(scope="module")
def incremental_mixed(tmp_path_factory):
    """The incremental graph mixed by a plan with int8 LSTMs and fp16 projections (the plan a search
    could pick, both quantized forms side by side); the other precisions are the session's shared export."""
    from reference_runtime.artifacts.config import Precision, QuantizationPlan, write_plan

    tmp = tmp_path_factory.mktemp("rotations-incremental")
    plan = write_plan(tmp / "plan.json", QuantizationPlan(
        {}, op_types={"LSTM": Precision.INT8, "MatMul": Precision.FP16, "Gemm": Precision.FP16}))
    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), tmp / "export", modes=("incremental",),
                     formats=("onnx",), precisions=("mixed",), plan_path=plan, progress=False)
    return tmp / "export" / "incremental_mixed.onnx"


@pytest.fixture(scope="module")
def imu():
    return load_sequence(GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").imu[:FRAMES]


@pytest.mark.parametrize("name", ARTIFACTS)
def test_pose_output_is_orthonormal(demo_stream_all, imu, name):
    check_orthonormal(demo_stream_all / name, imu)


@pytest.mark.parametrize("name", INCREMENTAL_ARTIFACTS)
def test_incremental_pose_output_is_orthonormal(demo_incremental_all, incremental_mixed, imu, name):
    check_orthonormal(incremental_mixed if name == incremental_mixed.name else demo_incremental_all / name, imu)


def check_orthonormal(path, imu):
    name = path.name
    pose = make_backend(backend_for_artifact(path), None, artifact=path).run(imu)["pose"].astype(np.float64)
    assert pose.shape == (FRAMES, 24, 3, 3)
    gram = np.swapaxes(pose, -1, -2) @ pose
    orthogonality = float(np.abs(gram - np.eye(3)).max())
    determinant = float(np.abs(np.linalg.det(pose) - 1.0).max())
    assert orthogonality <= TOLERANCE and determinant <= TOLERANCE, (
        f"{name}: max |R^T R - I| = {orthogonality:.3g}, max |det R - 1| = {determinant:.3g}")
