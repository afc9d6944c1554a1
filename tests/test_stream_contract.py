"""One step-backend contract, one stream runner: physics, fault guards and gap filling behave the same
through the torch reference, onnxruntime and the Core ML interpreter (real exports of the demo
checkpoint), and the torch-free runtime replays a Core ML package."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from reference_runtime.backends.base import BACKEND_NAMES, StepBackend
from reference_runtime.backends.results import split_flags
from reference_runtime.constants import IMU_DIM
from reference_runtime.frontend.faults import RESET_AFTER_EMPTY_FRAMES, SITE_SLOTS, drop_site, timestamps_with_gaps

from mobileposer_export.backends import make_backend
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from mobileposer_export.export.parity import plausible_imu
from reference_runtime.comparator.budgets import budget_section, load_budgets

from test_runtime_support import REPO

FRAMES = 48
EMPTY = (18, 18 + RESET_AFTER_EMPTY_FRAMES + 1)  # a run of frames with no device at all
NAN_FRAME, DROP = 6, (9, 13)                       # a NaN in one site; one device gone for 4 frames
GAP_BEFORE, GAP = 42, 3                            # 3 frames' time missing before frame 42
BACKENDS = ("torch", "onnx", "coreml")
SECTIONS = {"onnx": "accuracy.fp32", "coreml": "accuracy.coreml-fp32"}  # against torch, physics off
BUDGETS = load_budgets(GOLDEN_DIR / "budgets.toml")


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    out = tmp_path_factory.mktemp("contract") / "export"
    cmd = [sys.executable, "-m", "mobileposer_export", "export", str(DEMO_CHECKPOINT), "--out", str(out),
           "--mode", "stream", "--format", "onnx,coreml", "--precision", "fp32"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    return {"onnx": out / "stream_fp32.onnx", "coreml": out / "stream_fp32_ios17.mlpackage",
            "coreml-ios18": out / "stream_fp32_ios18.mlpackage"}


def open_backend(kind, demo, artifacts, physics=False):
    checkpoint, skeleton = demo
    if kind == "torch":
        return make_backend("torch", "stream", checkpoint=checkpoint, skeleton=skeleton, physics=physics)
    return make_backend(kind.split("-")[0], "stream", artifact=artifacts[kind], physics=physics)


@pytest.fixture(scope="module")
def faulty():
    """The same input for every backend: a NaN, a dropped device, a long empty run, a timestamp gap."""
    imu = plausible_imu(FRAMES, "lw_rp_h", seed=5)
    imu[NAN_FRAME, SITE_SLOTS[0, 4]] = np.nan
    imu = drop_site(imu, DROP[0], DROP[1], 4)
    imu[EMPTY[0]:EMPTY[1]] = 0.0
    return imu, timestamps_with_gaps(FRAMES, {GAP_BEFORE: GAP})


@pytest.fixture(scope="module")
def runs(demo, artifacts, faulty):
    imu, timestamps = faulty
    return {(kind, physics): open_backend(kind, demo, artifacts, physics).run(imu, timestamps)
            for kind in BACKENDS for physics in (False, True)}


def test_every_backend_meets_the_contract(demo, artifacts):
    names = set()
    for kind in BACKENDS:
        backend = open_backend(kind, demo, artifacts).backend
        assert isinstance(backend, StepBackend), kind
        assert backend.precision == "fp32" and backend.mode == "stream" and backend.lookahead == 4
        assert backend.card.mode == "stream" and backend.card.skeleton.same_as(demo[1])
        names.add(backend.name)
    assert names == set(BACKEND_NAMES)


@pytest.mark.parametrize("physics", [False, True], ids=["plain", "physics"])
def test_guards_and_gap_filling_flag_the_same_frames_on_every_backend(runs, physics):
    flags = {kind: split_flags(runs[kind, physics]["flags"]) for kind in BACKENDS}
    torch_flags = flags["torch"]
    assert torch_flags[NAN_FRAME] == ["held:left_wrist"]
    assert all("no_devices" in torch_flags[i] for i in range(*EMPTY))
    assert "gap_reset" in torch_flags[EMPTY[1]]
    assert f"gap_filled:{GAP}" in torch_flags[GAP_BEFORE]
    if physics:  # physics ran: every backend's frames are refined (fallbacks flagged alike)
        assert not np.array_equal(runs["torch", True]["tran"], runs["torch", False]["tran"])
    for kind in ("onnx", "coreml"):
        assert flags[kind] == torch_flags, kind
        assert set(runs[kind, physics]) == set(runs["torch", physics]), kind


@pytest.mark.parametrize("kind", ["onnx", "coreml"])
def test_fp32_backends_agree_with_torch_within_their_budgets(runs, kind):
    for physics, section in ((False, SECTIONS[kind]), (True, "accuracy.fp32-physics")):
        limits = budget_section(BUDGETS, section, GOLDEN_DIR / "budgets.toml")
        got, ref = runs[kind, physics], runs["torch", physics]
        np.testing.assert_array_equal(got["frame_index"], ref["frame_index"])
        for key in ("pose", "joints", "tran", "contact_logits"):
            limit = limits.get(f"{key}_max_abs_max")
            if limit is not None:
                diff = float(np.abs(got[key].astype(np.float64) - ref[key]).max())
                assert diff <= limit, (kind, physics, key, diff, limit)
        # forward kinematics and contact probabilities are the runner's, computed the same way
        assert float(np.abs(got["global_joints"] - ref["global_joints"]).max()) <= 0.02
        assert float(np.abs(got["contact_prob"] - ref["contact_prob"]).max()) <= 1e-4


@pytest.mark.parametrize("kind", BACKENDS + ("coreml-ios18",))
def test_nonfinite_output_keeps_the_backend_state(demo, artifacts, kind):
    """Past the runner's guard, a NaN frame makes the outputs NaN: step() says so and keeps its state."""
    imu = plausible_imu(12, "lw_rp_h", seed=2)
    backend = open_backend(kind, demo, artifacts).backend
    backend.reset()
    clean = [backend.step(frame) for frame in imu]
    backend.reset()
    for frame in imu[:6]:
        backend.step(frame)
    assert backend.step(np.full(IMU_DIM, np.nan, dtype=np.float32)) is None
    rest = [backend.step(frame) for frame in imu[6:]]
    for a, b in zip(rest, clean[6:]):
        np.testing.assert_array_equal(a.tran, b.tran)
        np.testing.assert_array_equal(a.pose, b.pose)


TORCH_FREE_COREML = textwrap.dedent("""
    import sys
    sys.modules["torch"] = None          # any import of torch now fails
    from reference_runtime.cli import main
    main(sys.argv[1:])
    assert "mobileposer_export" not in sys.modules and sys.modules["torch"] is None
""")


def test_runtime_replays_a_coreml_package_without_torch(demo, artifacts, tmp_path):
    imu = plausible_imu(24, "lw_rp_h", seed=9)
    np.savez(tmp_path / "in.npz", imu=imu)
    out = tmp_path / "out.npz"
    done = subprocess.run([sys.executable, "-c", TORCH_FREE_COREML, "replay", str(tmp_path / "in.npz"),
                           "--artifact", str(artifacts["coreml"]), "--out", str(out), "--json"],
                          capture_output=True, text=True, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["frames"] == 24
    reference = open_backend("torch", demo, artifacts).run(imu)
    limits = budget_section(BUDGETS, "accuracy.coreml-fp32", GOLDEN_DIR / "budgets.toml")
    with np.load(out) as data:
        for key in ("pose", "joints", "tran", "contact_logits"):
            diff = float(np.abs(data[key].astype(np.float64) - reference[key]).max())
            assert diff <= limits[f"{key}_max_abs_max"], (key, diff)
