"""Shared fixtures. Tests that need ../shared skip with a clear reason when it is absent."""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path

# One thread per OpenMP / BLAS pool in every test process and the mpx subprocesses they start, set
# before numpy loads: `make test` runs two workers on two cores, and pools sized to the machine then
# oversubscribe it (a k-means palettization beside a busy worker: 32 s wall with the default pool,
# 23 s with one thread). Torch and onnxruntime take their thread counts from each test explicitly.
for _pool in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_pool, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
RELEASE_DIR = SHARED / "fixtures" / "release_layout"


# Files of several CPU-minutes each (measured on 2 cores), longest first, handed to the test workers
# before the rest: `make test` gives each worker whole files (--dist loadfile) in collection order, so
# one of these collected last would run alone after the other worker had finished.
LONG_FILES = ("test_golden.py", "test_golden_coreml.py", "test_incremental_coreml.py", "test_measured_precision.py",
              "test_report.py", "test_export.py", "test_incremental_export.py", "test_quantize.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable: order within a file is kept


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The directory `build(directory)` writes, built once per test session however many xdist workers
    ask: the first builds it under a lock, the others wait and reuse it. Several files need the same
    exports (a minute or more each), and a session fixture alone is per worker."""
    basetemp = tmp_path_factory.getbasetemp()
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")  # the same in one session's workers, new each session
    root = basetemp.parent / f"built-once-{run}" if run else basetemp / "built-once"
    root.mkdir(exist_ok=True)
    directory, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(directory, ignore_errors=True)  # what a worker that failed part-way left
            build(directory)
            done.touch()
    return directory


def _need_shared():
    if not RELEASE_DIR.is_dir():
        pytest.skip(f"needs the release-layout fixture at {RELEASE_DIR} (../shared is absent)")


@pytest.fixture(scope="session")
def release_dir() -> Path:
    _need_shared()
    return RELEASE_DIR


@pytest.fixture(scope="session")
def release_checkpoint(release_dir):
    from mobileposer_export.model.checkpoints import load_checkpoint
    return load_checkpoint(release_dir / "release_layout_seed1234.pt")


@pytest.fixture(scope="session")
def release_skeleton(release_dir):
    from reference_runtime.body.skeleton import load_skeleton
    return load_skeleton(release_dir / "rest_joints.json")


@pytest.fixture(scope="session")
def release_outputs(release_dir):
    with np.load(release_dir / "release_outputs_lw_rp_h.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def export_dir(tmp_path_factory, release_dir):
    """The release-layout weights' export (test_runtime_support.exported_artifacts), made once a session."""
    from test_runtime_support import exported_artifacts
    return exported_artifacts(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def skeleton():
    """The default (SMPL-like) skeleton."""
    from reference_runtime.body.skeleton import default_skeleton
    return default_skeleton()


@pytest.fixture(scope="session")
def seeded_checkpoint():
    """A release-layout model that needs nothing from ../shared."""
    from mobileposer_export.model.checkpoints import Checkpoint, seeded_model
    return Checkpoint(seeded_model(7).state_dict(), "seeded")


@pytest.fixture(scope="session")
def mpx():
    """mpx(*argv): the exit code of the `mpx` CLI run in this process (arguments str()-ed)."""
    from mobileposer_export.cli import main

    def run(*argv) -> int:
        with pytest.raises(SystemExit) as exit_info:
            main([str(a) for a in argv])
        return exit_info.value.code
    return run


@pytest.fixture(scope="session")
def seeded_coreml_export(tmp_path_factory, seeded_checkpoint) -> Path:
    """The seeded model's stream Core ML packages, fp32, coreml-w8 and coreml-p4, for every target. Read-only."""
    from mobileposer_export.export.pipeline import export_artifacts
    from reference_runtime.body.skeleton import default_skeleton

    return built_once(tmp_path_factory, "seeded-coreml", lambda out: export_artifacts(
        seeded_checkpoint, default_skeleton(), out, modes=("stream",), formats=("coreml",),
        precisions=("fp32", "coreml-w8", "coreml-p4"), progress=False))


@pytest.fixture(scope="session")
def demo():
    """(checkpoint, skeleton) of the bundled demo checkpoint."""
    return _demo_checkpoint()


@pytest.fixture(scope="session")
def demo_model(demo):
    """(model, skeleton) of the demo checkpoint; tests that need it skip at module level when it is absent."""
    checkpoint, skeleton = demo
    return checkpoint.build_model(), skeleton


def _demo_checkpoint():
    from mobileposer_export.defaults import DEMO_CHECKPOINT, resolve_skeleton_for
    from mobileposer_export.model.checkpoints import load_checkpoint

    if not DEMO_CHECKPOINT.is_file():
        pytest.skip(f"needs the demo checkpoint {DEMO_CHECKPOINT}")
    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    return checkpoint, resolve_skeleton_for(checkpoint)


def _demo_built_once(tmp_path_factory, name, **export_options) -> Path:
    from mobileposer_export.export.pipeline import export_artifacts

    checkpoint, skeleton = _demo_checkpoint()
    return built_once(tmp_path_factory, name, lambda out: export_artifacts(
        checkpoint, skeleton, out, progress=False, **export_options))


@pytest.fixture(scope="session")
def demo_export(tmp_path_factory) -> Path:
    """The demo checkpoint's stream graphs, ONNX fp32 and int8 (so golden verify has its goldens), exported
    once per session. Read-only: a test that changes files copies it first."""
    return _demo_built_once(tmp_path_factory, "demo-stream-onnx", modes=("stream",), formats=("onnx",),
                            precisions=("fp32", "int8"))


# The demo checkpoint's graphs at every precision (window: ONNX and Core ML, mixed by the golden plan;
# incremental: ONNX), shared by the golden suite and the orthonormality checks. Read-only.
DEMO_STREAM_PRECISIONS = ("fp32", "fp16", "int8", "int8-static", "mixed")
DEMO_INCREMENTAL_PRECISIONS = ("fp32", "fp16", "int8", "int8-static")


@pytest.fixture(scope="session")
def demo_stream_all(tmp_path_factory) -> Path:
    from mobileposer_export.defaults import GOLDEN_DIR

    return _demo_built_once(tmp_path_factory, "demo-stream-all", modes=("stream",), formats=("onnx", "coreml"),
                            precisions=DEMO_STREAM_PRECISIONS, plan_path=GOLDEN_DIR / "plans" / "demo_stream_mixed.json")


@pytest.fixture(scope="session")
def demo_compat_fp32(tmp_path_factory) -> Path:
    return _demo_built_once(tmp_path_factory, "demo-compat-fp32", modes=("compat",), formats=("onnx", "coreml"),
                            precisions=("fp32",))


@pytest.fixture(scope="session")
def demo_artifact(demo_stream_all, demo_compat_fp32):
    """name -> path of a demo artifact: compat fp32, or stream at any precision (ONNX, .ort, Core ML)."""
    return lambda name: (demo_compat_fp32 if name.startswith("compat_") else demo_stream_all) / name


@pytest.fixture(scope="session")
def demo_incremental_all(tmp_path_factory) -> Path:
    return _demo_built_once(tmp_path_factory, "demo-incremental-all", modes=("incremental",), formats=("onnx",),
                            precisions=DEMO_INCREMENTAL_PRECISIONS)


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    import torch
    torch.set_num_threads(1)
