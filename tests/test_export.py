"""Exported step graphs (ONNX, .ort, Core ML iOS17/iOS18) against the torch float reference.

One export per session (fp32: ONNX + Core ML, both modes; fp16: Core ML), reused by every test.
The parity model is the seeded release-layout model with its pose head's last layer scaled by
POSE_HEAD_GAIN: at random initialisation the pose head emits r6d vectors of norm ~0.02 where a
trained model's are ~1, and the r6d normalisation then amplifies float32 rounding (~1e-7) by ~250x.
The gain restores trained-like norms without touching anything the export does.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from mobileposer_export.model.checkpoints import Checkpoint, save_release_state_dict, seeded_model
from reference_runtime.backends.coreml import CoreMLBackend
from reference_runtime.backends.coreml_mil import MILProgram
from reference_runtime.runner import Runner
from reference_runtime.stream import StreamRunner
from mobileposer_export.export.parity import max_abs_diff, plausible_imu
from mobileposer_export.export.pipeline import export_artifacts
from mobileposer_export.export.step_graph import INPUT_NAMES, OUTPUT_NAMES, STATE_SPECS, StepGraph, initial_states
from mobileposer_export.model.torch_backend import TorchReference
from reference_runtime.artifacts.manifest import CARD_KEY, artifact_digest, load_manifest
from reference_runtime.errors import InputError

FRAMES = 600  # the parity runs against torch carry state over this many frames
SHORT = 300  # the shorter Core ML runs (the numpy MIL interpreter takes ~20 ms a frame)
POSE_HEAD_GAIN = 40.0
ALL_KEYS = ("pose", "joints", "tran", "contact_logits")


def _cli(argv) -> int:
    from mobileposer_export.cli import main
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    return exit_info.value.code


@pytest.fixture(scope="session")
def parity_checkpoint() -> Checkpoint:
    model = seeded_model(7)
    with torch.no_grad():
        model.pose_net.linear2.weight.mul_(POSE_HEAD_GAIN)
        model.pose_net.linear2.bias.mul_(POSE_HEAD_GAIN)
    return Checkpoint(model.state_dict(), "seeded", sha256="seeded-7-gain-40")


@pytest.fixture(scope="session")
def imu() -> np.ndarray:
    return plausible_imu(FRAMES, "lw_rp_h", seed=3)


@pytest.fixture(scope="session")
def exports(tmp_path_factory, parity_checkpoint, skeleton):
    root = tmp_path_factory.mktemp("exports")
    fp32 = export_artifacts(parity_checkpoint, skeleton, root / "fp32", progress=False)
    fp16 = export_artifacts(parity_checkpoint, skeleton, root / "fp16", modes=("stream",), formats=("coreml",),
                            precisions=("fp16",), progress=False)
    return {"fp32": root / "fp32", "fp16": root / "fp16", "seconds": fp32.total_seconds + fp16.total_seconds}


@pytest.fixture(scope="session")
def torch_outputs(parity_checkpoint, skeleton, imu):
    model = parity_checkpoint.build_model()
    return {mode: StreamRunner(TorchReference(model, skeleton, mode)).run(imu) for mode in ("stream", "compat")}


@pytest.fixture(scope="session")
def coreml_fp32_outputs(exports, imu):
    """compat over all FRAMES, stream over SHORT (the interpreter is the slow part of this file)."""
    return {mode: StreamRunner(CoreMLBackend(exports["fp32"] / f"{mode}_fp32_ios17.mlpackage")).run(
                imu if mode == "compat" else imu[:SHORT])
            for mode in ("stream", "compat")}


# --- manifest, card, graph form ----------------------------------------------------------------------

def test_manifest_lists_every_artifact_with_matching_hashes(exports):
    manifest = load_manifest(exports["fp32"]).raw
    names = sorted(entry["path"] for entry in manifest["artifacts"])
    expected = sorted(f"{m}_fp32{s}" for m in ("stream", "compat") for s in (".onnx", ".ort", "_ios17.mlpackage", "_ios18.mlpackage"))
    assert names == expected
    load_manifest(exports["fp32"]).verify_all()
    load_manifest(exports["fp16"]).verify_all()
    for entry in manifest["artifacts"]:
        assert (entry["sha256"], entry["bytes"]) == artifact_digest(exports["fp32"] / entry["path"])
        assert entry["state"] == ("mlstate" if entry["path"].endswith("_ios18.mlpackage") else "explicit")
        if entry["format"] == "ort":
            config = exports["fp32"] / entry["required_operators"]["path"]
            assert "LSTM" in config.read_text()
    # the manifest notices a changed file
    tampered = exports["fp32"].parent / "tampered"
    shutil.copytree(exports["fp32"], tampered)
    with open(tampered / "stream_fp32.ort", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(InputError) as info:
        load_manifest(tampered).verify_all()
    assert info.value.file == str(tampered / "stream_fp32.ort") and info.value.field.endswith(".sha256")


def test_model_card_is_enough_to_own_the_state_loop(exports, skeleton):
    model = onnx.load(str(exports["fp32"] / "stream_fp32.onnx"))
    card = json.loads({p.key: p.value for p in model.metadata_props}[CARD_KEY])
    for key in ("format_version", "fps", "window", "output_index", "sites", "acc_scale", "vel_scale", "trained_combos",
                "mode", "precision", "source_checkpoint_sha256", "skeleton", "floor_y", "exporter_versions", "states"):
        assert key in card, key
    assert (card["format_version"], card["fps"], card["window"], card["output_index"]) == (1, 30, 45, 40)
    assert (card["mode"], card["precision"], card["acc_scale"], card["vel_scale"]) == ("stream", "fp32", 30, 2)
    assert card["floor_y"] == pytest.approx(skeleton.floor_y)
    assert [s["name"] for s in card["states"]] == [s.name for s in STATE_SPECS]
    initial = initial_states(skeleton)
    for state in card["states"]:
        np.testing.assert_array_equal(np.asarray(state["initial"], dtype=np.float32), initial[state["name"]])
    np.testing.assert_allclose(np.asarray(card["states"][4]["initial"]), skeleton.rest_feet)
    assert set(card["exporter_versions"]) == {"torch", "onnx", "onnxruntime", "coremltools", "mobileposer_export"}


def test_onnx_graph_is_checked_static_and_named_by_contract(exports):
    model = onnx.load(str(exports["fp32"] / "compat_fp32.onnx"))
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert [i.name for i in model.graph.input] == list(INPUT_NAMES)
    assert [o.name for o in model.graph.output] == list(OUTPUT_NAMES)
    for value in list(model.graph.input) + list(model.graph.output):
        assert all(d.HasField("dim_value") for d in value.type.tensor_type.shape.dim), value.name


# --- parity --------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["stream", "compat"])
def test_onnx_fp32_matches_torch(exports, imu, torch_outputs, mode):
    got = Runner(exports["fp32"] / f"{mode}_fp32.onnx").run(imu)
    diff = max_abs_diff(got, torch_outputs[mode], ALL_KEYS + ("joint_velocity",))
    assert max(diff.values()) <= 1e-5, diff
    np.testing.assert_array_equal(got["frame_index"], np.maximum(0, np.arange(FRAMES) - 4))  # facts page: frame i - 4


def test_ort_form_loads_and_matches_onnx(exports, imu):
    onnx_out = Runner(exports["fp32"] / "compat_fp32.onnx").run(imu[:SHORT])
    ort_out = Runner(exports["fp32"] / "compat_fp32.ort").run(imu[:SHORT])
    assert max(max_abs_diff(ort_out, onnx_out).values()) <= 1e-6


@pytest.mark.parametrize("mode", ["stream", "compat"])
def test_coreml_fp32_interpreter_matches_torch(coreml_fp32_outputs, torch_outputs, mode):
    got = coreml_fp32_outputs[mode]
    ref = {k: v[:len(got["pose"])] for k, v in torch_outputs[mode].items()}
    diff = max_abs_diff(got, ref, ALL_KEYS + ("joint_velocity",))
    assert max(diff.values()) <= 1e-4, diff


def test_ios18_mlstate_matches_torch(exports, imu, torch_outputs):
    stateful = StreamRunner(CoreMLBackend(exports["fp32"] / "compat_fp32_ios18.mlpackage")).run(imu[:SHORT])
    diff = max_abs_diff(stateful, {k: v[:SHORT] for k, v in torch_outputs["compat"].items()}, ALL_KEYS)
    # the MLState copy keeps each state as two float16 parts (~22 significant bits), not 24
    assert max(diff.values()) <= 1e-4, diff


def test_coreml_fp16_within_budget(exports, imu, torch_outputs):
    """fp16 budget: outputs are O(1) (rotations, metres, logits); fp16 carries 11 significant bits
    (relative rounding 4.9e-4) and ~40 rounded ops lie between input and output, so each output may
    differ by a few 1e-3 relative; translation integrates 600 rounded velocities, so it is judged
    relative to the distance travelled (600-frame numbers are in the export report)."""
    ref = {k: v[:SHORT] for k, v in torch_outputs["stream"].items()}
    travelled = np.abs(np.diff(ref["tran"], axis=0)).sum(axis=0).max()
    for target in ("ios17", "ios18"):
        diff = max_abs_diff(StreamRunner(CoreMLBackend(exports["fp16"] / f"stream_fp16_{target}.mlpackage")).run(imu[:SHORT]), ref)
        assert diff["pose"] <= 2e-2, (target, diff)
        assert diff["joints"] <= 1e-2 * np.abs(ref["joints"]).max(), (target, diff)
        assert diff["contact_logits"] <= 1e-2 * max(1.0, np.abs(ref["contact_logits"]).max()), (target, diff)
        assert diff["tran"] <= 2e-2 * travelled, (target, diff, travelled)


def test_pruned_graph_equals_unpruned(parity_checkpoint, skeleton, imu):
    model = parity_checkpoint.build_model()
    for mode in ("stream", "compat"):
        graphs = [StepGraph(model, skeleton, mode, pruned=p).eval() for p in (True, False)]
        states = [{k: torch.from_numpy(v) for k, v in initial_states(skeleton).items()} for _ in graphs]
        with torch.no_grad():
            for frame in imu[:30]:
                outs = []
                for graph, state in zip(graphs, states):
                    out = graph(torch.from_numpy(frame).reshape(1, 60), *[state[s.name] for s in STATE_SPECS])
                    nxt = dict(zip(OUTPUT_NAMES, out))
                    for s in STATE_SPECS:
                        state[s.name] = nxt[s.output]
                    outs.append(out)
                for a, b in zip(*outs):
                    assert float((a - b).abs().max()) <= 1e-5  # same maths, separately rounded LSTM kernels


def test_compat_onnx_matches_release_fixture(tmp_path, release_checkpoint, release_skeleton, release_outputs):
    export_artifacts(release_checkpoint, release_skeleton, tmp_path / "release", modes=("compat",), formats=("onnx",),
                     progress=False)
    got = Runner(tmp_path / "release" / "compat_fp32.onnx").run(release_outputs["imu"])
    diff = {k: float(np.abs(got[k] - release_outputs[f"online_{k}"]).max()) for k in ALL_KEYS}
    assert max(diff.values()) <= 1e-4, diff


# --- the numpy MIL interpreter ---------------------------------------------------------------------

def test_interpreter_runs_without_torch(exports, imu, torch_outputs):
    package = exports["fp32"] / "stream_fp32_ios18.mlpackage"
    script = (
        "import sys, numpy as np\n"
        "from reference_runtime.backends.coreml import CoreMLBackend\n"
        "from reference_runtime.stream import StreamRunner\n"
        f"out = StreamRunner(CoreMLBackend({str(package)!r})).run(np.load(sys.argv[1]))\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "np.save(sys.argv[2], out['joints'])\n")
    np.save(exports["fp32"].parent / "imu10.npy", imu[:10])
    result = subprocess.run([sys.executable, "-c", script, str(exports["fp32"].parent / "imu10.npy"),
                             str(exports["fp32"].parent / "joints10.npy")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    np.testing.assert_allclose(np.load(exports["fp32"].parent / "joints10.npy"), torch_outputs["stream"]["joints"][:10],
                               rtol=0, atol=1e-4)


def test_unknown_mil_op_is_named(exports, tmp_path):
    from coremltools.proto import Model_pb2
    from reference_runtime.backends.coreml_mil import MODEL_FILE
    package = tmp_path / "bad.mlpackage"
    shutil.copytree(exports["fp32"] / "stream_fp32_ios17.mlpackage", package)
    model = Model_pb2.Model()
    model.ParseFromString((package / MODEL_FILE).read_bytes())
    ops = model.mlProgram.functions["main"].block_specializations["CoreML7"].operations
    next(op for op in ops if op.type == "relu").type = "softsign_plus"
    (package / MODEL_FILE).write_bytes(model.SerializeToString())
    with pytest.raises(NotImplementedError, match="softsign_plus"):
        MILProgram(package)


def test_constexpr_weight_ops_match_their_formulas(tmp_path):
    """int8 affine, 2-bit palettised (LUT) and blockwise-scaled weights, built with coremltools' MIL builder."""
    import coremltools as ct
    from coremltools.converters.mil import Builder as mb

    rng = np.random.default_rng(0)
    q = rng.integers(-128, 127, size=(6, 4), dtype=np.int8)
    zero = rng.integers(-3, 3, size=(6,), dtype=np.int8)
    scale = rng.uniform(0.01, 0.1, size=(6,)).astype(np.float32)
    lut = rng.normal(size=(4,)).astype(np.float32)
    lut_idx = rng.integers(0, 4, size=(6, 4)).astype(np.uint8)
    packed = (lut_idx.reshape(-1, 4) << np.array([0, 2, 4, 6], dtype=np.uint8)).sum(axis=1).astype(np.uint8)
    block_scale = rng.uniform(0.01, 0.1, size=(6, 2)).astype(np.float32)
    x = rng.normal(size=(1, 4)).astype(np.float32)

    @mb.program(input_specs=[mb.TensorSpec(shape=(1, 4))], opset_version=ct.target.iOS16)
    def ios16(x):
        w_affine = mb.constexpr_affine_dequantize(quantized_data=q, zero_point=zero, scale=scale, axis=0)
        w_lut = mb.constexpr_lut_to_dense(indices=packed, lut=lut, shape=np.array([6, 4], dtype=np.uint32))
        return mb.add(x=mb.linear(x=x, weight=w_affine), y=mb.linear(x=x, weight=w_lut))

    @mb.program(input_specs=[mb.TensorSpec(shape=(1, 4))], opset_version=ct.target.iOS18)
    def ios18(x):
        return mb.linear(x=x, weight=mb.constexpr_blockwise_shift_scale(data=q, scale=block_scale))

    expected = {
        "ios16": x @ ((q.astype(np.float32) - zero[:, None]) * scale[:, None]).T + x @ lut[lut_idx].T,
        "ios18": x @ (q.astype(np.float32) * np.repeat(block_scale, 2, axis=1)).T,
    }
    for name, program, target in (("ios16", ios16, ct.target.iOS16), ("ios18", ios18, ct.target.iOS18)):
        model = ct.convert(program, convert_to="mlprogram", minimum_deployment_target=target,
                           compute_precision=ct.precision.FLOAT32)
        model.save(str(tmp_path / f"{name}.mlpackage"))
        prog = MILProgram(tmp_path / f"{name}.mlpackage")
        ops = [op.type for op in prog.block.operations]
        assert any(op.startswith("constexpr_") for op in ops), ops  # the compressed form survived conversion
        (out,) = prog.run({next(iter(prog.inputs)): x}).values()
        np.testing.assert_allclose(out, expected[name], rtol=1e-5, atol=1e-6)


# --- bad input and atomicity ----------------------------------------------------------------------

def test_corrupt_or_truncated_artifacts_are_input_errors(exports, tmp_path, imu):
    data = (exports["fp32"] / "compat_fp32.onnx").read_bytes()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError, match="truncated or corrupt"):
        Runner(tmp_path / "cut.onnx")
    (tmp_path / "cut.ort").write_bytes((exports["fp32"] / "compat_fp32.ort").read_bytes()[:5000])
    with pytest.raises(InputError):
        Runner(tmp_path / "cut.ort")
    package = tmp_path / "cut.mlpackage"
    shutil.copytree(exports["fp32"] / "compat_fp32_ios17.mlpackage", package)
    weights = package / "Data" / "com.apple.CoreML" / "weights" / "weight.bin"
    weights.write_bytes(weights.read_bytes()[:100000])
    with pytest.raises(InputError, match="truncated"):
        CoreMLBackend(package)
    model_file = package / "Data" / "com.apple.CoreML" / "model.mlmodel"
    model_file.write_bytes(model_file.read_bytes()[:777])
    with pytest.raises(InputError, match="truncated or corrupt"):
        CoreMLBackend(package)
    np.savez(tmp_path / "in.npz", imu=imu[:8])
    assert _cli(["replay", str(tmp_path / "in.npz"), "--artifact", str(tmp_path / "cut.onnx"),
                 "--out", str(tmp_path / "o.npz")]) == 2
    assert _cli(["inspect", str(package)]) == 2


def test_export_of_truncated_checkpoint_exits_2_and_leaves_nothing(tmp_path):
    ckpt = tmp_path / "model.pt"
    save_release_state_dict(ckpt, seeded_model(1))
    ckpt.write_bytes(ckpt.read_bytes()[:4096])
    assert _cli(["export", str(ckpt), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


def test_failed_export_leaves_no_partial_directory(tmp_path, parity_checkpoint, skeleton, monkeypatch):
    from mobileposer_export.export import coreml_export

    def fail(*args, **kwargs):
        raise RuntimeError("converter failed")
    monkeypatch.setattr(coreml_export, "convert_coreml", fail)
    with pytest.raises(RuntimeError, match="converter failed"):
        export_artifacts(parity_checkpoint, skeleton, tmp_path / "out", modes=("stream",), progress=False)
    assert list(tmp_path.iterdir()) == []


def test_option_values_are_checked(tmp_path):
    assert _cli(["export", "--out", str(tmp_path / "o"), "--mode", "offline"]) == 2
    assert _cli(["export", "--out", str(tmp_path / "o"), "--format", "tflite"]) == 2
    assert _cli(["export", "--out", str(tmp_path / "o"), "--precision", "int4"]) == 2
    assert _cli(["export", "--out", str(tmp_path / "o"), "--format", "onnx", "--precision", "coreml-p6"]) == 2
    assert _cli(["export", "--out", str(tmp_path / "o"), "--format", "onnx", "--precision", "mixed"]) == 2  # no --plan
    assert not (tmp_path / "o").exists()


# --- CLI -------------------------------------------------------------------------------------------

def test_replay_with_artifact_and_skeleton_check(exports, imu, tmp_path, skeleton, release_skeleton):
    np.savez(tmp_path / "in.npz", imu=imu[:30])
    artifact = exports["fp32"] / "stream_fp32.onnx"
    assert _cli(["replay", str(tmp_path / "in.npz"), "--artifact", str(artifact), "--out", str(tmp_path / "o.npz")]) == 0
    with np.load(tmp_path / "o.npz") as data:
        expected = Runner(artifact).run(imu[:30])
        for key in ALL_KEYS:
            np.testing.assert_array_equal(data[key], expected[key])
    (tmp_path / "same.json").write_text(json.dumps(skeleton.to_dict()))
    (tmp_path / "other.json").write_text(json.dumps(release_skeleton.to_dict()))
    base = ["replay", str(tmp_path / "in.npz"), "--artifact", str(artifact), "--out", str(tmp_path / "p.npz")]
    assert _cli(base + ["--skeleton", str(tmp_path / "same.json")]) == 0
    assert _cli(base + ["--skeleton", str(tmp_path / "other.json")]) == 2
    assert _cli(base + ["--mode", "compat"]) == 2


def test_inspect_reports_card_ops_precision_and_hash(exports, capsys):
    manifest = {e["path"]: e for e in load_manifest(exports["fp32"]).raw["artifacts"]}
    for name in ("compat_fp32.onnx", "compat_fp32_ios18.mlpackage"):
        capsys.readouterr()
        assert _cli(["inspect", str(exports["fp32"] / name), "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["sha256"] == manifest[name]["sha256"] and info["bytes"] == manifest[name]["bytes"]
        assert info["model_card"]["mode"] == "compat"
        assert [s["name"] for s in info["states"]] == [s.name for s in STATE_SPECS]
        lstm = "LSTM" if name.endswith(".onnx") else "lstm"
        assert info["ops"][lstm] == 10
        assert info["op_precision"]["fp32"] > 0
    assert [s["name"] for s in info["mlstates"]] == [s.name for s in STATE_SPECS]
    assert _cli(["inspect", str(exports["fp16"] / "stream_fp16_ios17.mlpackage"), "--json"]) == 0
    fp16 = json.loads(capsys.readouterr().out)
    assert fp16["op_precision"]["fp16"] > fp16["op_precision"].get("fp32", 0)
