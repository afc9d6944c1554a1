"""Shared fixtures. Tests that need ../shared skip with a clear reason when it is absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
RELEASE_DIR = SHARED / "fixtures" / "release_layout"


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

    out = tmp_path_factory.mktemp("seeded_coreml") / "export"
    export_artifacts(seeded_checkpoint, default_skeleton(), out, modes=("stream",), formats=("coreml",),
                     precisions=("fp32", "coreml-w8", "coreml-p4"), progress=False)
    return out


@pytest.fixture(scope="session")
def demo():
    """(checkpoint, skeleton) of the bundled demo checkpoint."""
    from mobileposer_export.defaults import DEMO_CHECKPOINT, resolve_skeleton_for
    from mobileposer_export.model.checkpoints import load_checkpoint

    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    return checkpoint, resolve_skeleton_for(checkpoint)


@pytest.fixture(scope="session")
def demo_model(demo):
    """(model, skeleton) of the demo checkpoint; tests that need it skip at module level when it is absent."""
    checkpoint, skeleton = demo
    return checkpoint.build_model(), skeleton


@pytest.fixture(scope="session")
def demo_export(tmp_path_factory) -> Path:
    """The demo checkpoint's stream graphs, ONNX fp32 and int8 (so golden verify has its goldens), exported
    once per session. Read-only: a test that changes files copies it first."""
    from mobileposer_export.defaults import DEMO_CHECKPOINT, resolve_skeleton_for
    from mobileposer_export.export.pipeline import export_artifacts
    from mobileposer_export.model.checkpoints import load_checkpoint

    if not DEMO_CHECKPOINT.is_file():
        pytest.skip(f"needs the demo checkpoint {DEMO_CHECKPOINT}")
    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    out = tmp_path_factory.mktemp("demo_export") / "export"
    export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), out, modes=("stream",), formats=("onnx",),
                     precisions=("fp32", "int8"), progress=False)
    return out


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    import torch
    torch.set_num_threads(1)
