"""Core ML packages of the incremental step graph (issue 15): iOS17 explicit state and iOS18 MLState, at
every Core ML precision, run by the torch-free MIL interpreter against TorchReference(..., "incremental", L).

The demo checkpoint (a trained model, so the golden budgets mean what they say there) on one golden
sequence, lookahead 4 (the default) and 0 (the edge: no frame past the output). One module fixture per
form converts fp32, fp16 and mixed and compresses the fp32 package to coreml-w8 at both lookaheads, and
to coreml-p4 on iOS18 at lookahead 0, where a palettized joints net drifted (see coreml_quant
INCREMENTAL_NET_BITS), and on iOS17 at lookahead 4, where two LSTM ops share each forward weight:
k-means palettization takes ~25 s a package on this machine, so two cases here; test_coreml_proto
runs p4 in both forms' lookup-table layouts on the window graph. The conversion seconds
are printed at the end of the module (`pytest -s`).
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR

if not DEMO_CHECKPOINT.is_file():
    pytest.skip(f"needs the demo checkpoint {DEMO_CHECKPOINT}", allow_module_level=True)

from mobileposer_export.export.card import build_model_card  # noqa: E402
from mobileposer_export.export.coreml_export import convert_coreml  # noqa: E402
from mobileposer_export.export.incremental_graph import (  # noqa: E402
    IncrementalStepGraph, incremental_initial_states, incremental_names, incremental_state_specs,
)
from mobileposer_export.export.step_graph import RESULT_OUTPUTS  # noqa: E402
from mobileposer_export.model.torch_backend import TorchReference  # noqa: E402
from mobileposer_export.quantize.coreml_quant import compress_mlpackage  # noqa: E402
from mobileposer_export.validation.compare import load_sequence  # noqa: E402
from reference_runtime.backends.coreml import CoreMLBackend  # noqa: E402
from reference_runtime.backends.coreml_mil import MILProgram  # noqa: E402
from reference_runtime.comparator.budgets import budget_name, budget_section, check_budgets, load_budgets  # noqa: E402
from reference_runtime.comparator.comparison import budget_figures, pose_differences, summarize, tensor_errors  # noqa: E402
from reference_runtime.stream import StreamRunner  # noqa: E402

LOOKAHEADS = (4, 0)
CONVERTED = ("fp32", "fp16", "mixed")
# two palettized cases: (iOS18, lookahead 0), where 6-bit joints drifted, covers the LSTM lookup and bit
# choice; (iOS17, lookahead 4) the forward LSTM at o and past o sharing one weight (its palettization
# once failed there: two configs for one weight); the window graphs' p6/p4 are in test_coreml_proto
PALETTIZED = {("ios18", 0): "coreml-p4", ("ios17", 4): "coreml-p4"}
TARGETS = ("ios17", "ios18")


def _compressions(target: str, lookahead: int) -> tuple[str, ...]:
    palettized = PALETTIZED.get((target, lookahead))
    return ("coreml-w8",) + ((palettized,) if palettized else ())


PRECISIONS = {(t, la): CONVERTED + _compressions(t, la) for t in TARGETS for la in LOOKAHEADS}
ORTHONORMAL = 1e-5
SECONDS: dict[str, float] = {}


@pytest.fixture(scope="module")
def demo_step(demo):
    checkpoint, skeleton = demo
    return checkpoint, checkpoint.build_model(), skeleton


def _packages(tmp_path_factory, demo_step, target) -> dict[tuple[int, str], object]:
    checkpoint, model, skeleton = demo_step
    root = tmp_path_factory.mktemp(f"incremental_{target}")
    packages = {}
    for lookahead in LOOKAHEADS:
        step = IncrementalStepGraph(model, skeleton, lookahead)
        initial = incremental_initial_states(skeleton, lookahead)
        for precision in CONVERTED:
            path = root / f"incremental{lookahead}_{precision}_{target}.mlpackage"
            started = time.perf_counter()
            convert_coreml(step, initial, path, build_model_card(mode="incremental", precision=precision, checkpoint_sha256=checkpoint.sha256,
                                                                     skeleton=skeleton, lookahead=lookahead), target, precision)
            SECONDS[path.name] = time.perf_counter() - started
            packages[(lookahead, precision)] = path
        for precision in _compressions(target, lookahead):
            path = root / f"incremental{lookahead}_{precision}_{target}.mlpackage"
            started = time.perf_counter()
            compress_mlpackage(packages[(lookahead, "fp32")], path, precision)
            SECONDS[path.name] = time.perf_counter() - started
            packages[(lookahead, precision)] = path
    return packages


@pytest.fixture(scope="module")
def ios17(tmp_path_factory, demo_step):
    return _packages(tmp_path_factory, demo_step, "ios17")


@pytest.fixture(scope="module")
def ios18(tmp_path_factory, demo_step):
    return _packages(tmp_path_factory, demo_step, "ios18")


@pytest.fixture(scope="module")
def imu():
    return load_sequence(GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").imu  # 120 frames


@pytest.fixture(scope="module")
def reference(demo_step, imu):
    _, model, skeleton = demo_step
    return {lookahead: StreamRunner(TorchReference(model, skeleton, "incremental", lookahead)).run(imu)
            for lookahead in LOOKAHEADS}


@pytest.fixture(scope="module")
def interpreted(request, imu):
    """Interpreter outputs per (target, lookahead, precision), run once."""
    cache = {}

    def run(target, lookahead, precision):
        key = (target, lookahead, precision)
        if key not in cache:
            path = request.getfixturevalue(target)[(lookahead, precision)]
            cache[key] = StreamRunner(CoreMLBackend(path, use_coreml=False)).run(imu)
        return cache[key]
    yield run
    if SECONDS:
        print("\nconversion seconds:", {k: round(v, 2) for k, v in sorted(SECONDS.items())})


CASES = [(t, la, p) for (t, la), precisions in PRECISIONS.items() for p in precisions]


@pytest.mark.parametrize("target", ["ios17", "ios18"])
@pytest.mark.parametrize("lookahead", LOOKAHEADS)
def test_packages_carry_the_incremental_interface(request, target, lookahead):
    """iOS17: imu and every incremental state in, the results and every next state out; iOS18: imu in,
    the results out, every state an MLState of two float16 parts. The card states the lookahead, and
    the precision it claims is the one the program measures."""
    specs = incremental_state_specs(lookahead)
    input_names, output_names = incremental_names(lookahead)
    for precision in PRECISIONS[(target, lookahead)]:
        path = request.getfixturevalue(target)[(lookahead, precision)]
        backend = CoreMLBackend(path, use_coreml=False)  # checks the card's precision against the program
        assert (backend.mode, backend.lookahead, backend.precision) == ("incremental", lookahead, precision)
        program = MILProgram(path)
        if target == "ios17":
            assert list(program.inputs) == list(input_names)
            assert {n: program.inputs[n][0] for n in program.inputs} == {"imu": (1, 60), **{s.name: s.shape for s in specs}}
            assert program.output_names == list(output_names)
            assert not program.state_specs
        else:
            assert list(program.inputs) == ["imu"] and program.output_names == list(RESULT_OUTPUTS)
            assert {n: (shape, np.dtype(dt).name) for n, (shape, dt) in program.state_specs.items()} == {
                s.name: ((2, *s.shape), "float16") for s in specs}
            assert [s["name"] for s in backend.card.raw["mlstate"]] == [s.name for s in specs]


def _figures(ref: dict, got: dict, skeleton) -> dict[str, float]:
    return budget_figures(summarize([pose_differences(ref, got, skeleton)]), tensor_errors(ref, got))


@pytest.mark.parametrize("target, lookahead, precision", CASES)
def test_interpreter_within_budget_of_torch_reference(interpreted, reference, demo_step, request,
                                                      target, lookahead, precision):
    """Each package, interpreted, is within its [accuracy.coreml-<precision>] budget of the torch
    reference of the incremental mode at the same lookahead, and numbers its rows by that lookahead."""
    got = interpreted(target, lookahead, precision)
    ref = reference[lookahead]
    np.testing.assert_array_equal(got["frame_index"], ref["frame_index"])
    section = budget_name("coreml", precision)
    limits = budget_section(load_budgets(GOLDEN_DIR / "budgets.toml"), section, GOLDEN_DIR / "budgets.toml")
    figures = _figures(ref, got, demo_step[2])
    checks = check_budgets(limits, figures)
    assert checks and all(c.passed for c in checks), (section, [c.to_dict() for c in checks])


@pytest.mark.parametrize("target, lookahead, precision", CASES)
def test_pose_output_is_orthonormal(interpreted, imu, target, lookahead, precision):
    """The 6D decode stays float32 in every precision (as in the window graphs)."""
    pose = interpreted(target, lookahead, precision)["pose"].astype(np.float64)
    assert pose.shape == (len(imu), 24, 3, 3)
    orthogonality = float(np.abs(np.swapaxes(pose, -1, -2) @ pose - np.eye(3)).max())
    determinant = float(np.abs(np.linalg.det(pose) - 1.0).max())
    assert orthogonality <= ORTHONORMAL and determinant <= ORTHONORMAL, (orthogonality, determinant)


@pytest.mark.parametrize("target", ["ios17", "ios18"])
def test_torch_free_replay_runs_an_incremental_package(request, interpreted, imu, tmp_path, target):
    """`python -m reference_runtime replay X.mlpackage` with torch and coremltools unimportable gives the
    rows the in-process interpreter gives, numbered by the card's lookahead."""
    package = request.getfixturevalue(target)[(4, "fp16")]
    np.savez(tmp_path / "in.npz", imu=imu)
    script = ("import runpy, sys\n"
              "sys.modules['torch'] = None\n"
              "sys.modules['coremltools'] = None\n"
              "sys.argv = ['reference_runtime'] + sys.argv[1:]\n"
              "try:\n"
              "    runpy.run_module('reference_runtime', run_name='__main__')\n"
              "finally:\n"
              "    assert sys.modules['torch'] is None and 'mobileposer_export' not in sys.modules\n")
    result = subprocess.run([sys.executable, "-c", script, "replay", str(tmp_path / "in.npz"), "--artifact",
                             str(package), "--out", str(tmp_path / "out.npz")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    expected = interpreted(target, 4, "fp16")
    with np.load(tmp_path / "out.npz") as got:
        for key in ("pose", "joints", "tran", "contact_logits"):
            np.testing.assert_array_equal(got[key], expected[key].astype(got[key].dtype), err_msg=key)
        np.testing.assert_array_equal(got["frame_index"], np.maximum(0, np.arange(len(imu)) - 4))
