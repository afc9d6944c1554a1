"""Precision is measured from the graph, never copied from a card: relabelled artifacts are refused,
plan entries that cannot be applied fail, an fp16 .ort is fp16 on disk, .ort bytes are reproducible."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from mobileposer_export.export.pipeline import export_artifacts
from mobileposer_export.quantize import onnx_quant
from reference_runtime.artifacts.config import load_plan
from reference_runtime.errors import InputError
from reference_runtime.runner import Runner
from reference_runtime.body.skeleton import default_skeleton
from test_foundation import sinusoid_imu

REPO = Path(__file__).resolve().parent.parent
VELOCITY_WEIGHT = "velocity_net.linear2.weight"  # the velocity head's output projection (a Gemm)
GEMM = "/pose_net/linear2/Gemm"


def mpx(*args, module="mobileposer_export"):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True, cwd=REPO)


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def card_of(model: onnx.ModelProto) -> dict:
    return json.loads(next(p.value for p in model.metadata_props if p.key == "model_card"))


def set_card(model: onnx.ModelProto, card: dict) -> None:
    next(p for p in model.metadata_props if p.key == "model_card").value = json.dumps(card)


def ort_weight_elements(path) -> Counter:
    """Stored initializer elements per ONNX dtype name, read straight from the .ort flatbuffer."""
    from onnxruntime.tools.ort_format_model.ort_flatbuffers_py import fbs

    graph = fbs.InferenceSession.InferenceSession.GetRootAsInferenceSession(Path(path).read_bytes(), 0).Model().Graph()
    counts: Counter = Counter()
    for i in range(graph.InitializersLength()):
        t = graph.Initializers(i)
        counts[onnx.TensorProto.DataType.Name(t.DataType())] += int(np.prod([t.Dims(j) for j in range(t.DimsLength())]))
    return counts


@pytest.fixture(scope="module")
def seeded_exports(tmp_path_factory, seeded_checkpoint):
    """The same checkpoint exported twice (fp32 and fp16, stream, ONNX + .ort)."""
    root = tmp_path_factory.mktemp("measured")
    dirs = []
    for name in ("a", "b"):
        export_artifacts(seeded_checkpoint, default_skeleton(), root / name, modes=("stream",), formats=("onnx",),
                         precisions=("fp32", "fp16"), progress=False)
        dirs.append(root / name)
    return dirs


@pytest.fixture(scope="module")
def fp32_onnx(seeded_exports):
    return seeded_exports[0] / "stream_fp32.onnx"


# ----- a relabelled artifact -----

@pytest.mark.skipif(not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file(),
                    reason="needs golden/ and the demo checkpoint")
def consistent_card(manifest: dict) -> dict:
    """`manifest` with its own card's lists edited to the relabelled entries', as a forger consistent
    with itself would (the reader refuses a card that states other precisions than its entries)."""
    from reference_runtime.artifacts.manifest import listed_modes_and_precisions

    manifest["model_card"]["mode"], manifest["model_card"]["precision"] = listed_modes_and_precisions(manifest["artifacts"])
    return manifest


def test_fp32_graph_relabelled_int8_is_refused_by_verify(tmp_path):
    """An fp32 graph whose card and manifest say int8 (a velocity-head weight nudged so it is not the
    fp32 file) used to pass every int8 budget. Its budget now follows what the graph measures, and the
    card that disagrees with it is refused, naming a node."""
    from mobileposer_export.model.checkpoints import load_checkpoint
    from mobileposer_export.defaults import resolve_skeleton_for

    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    out = tmp_path / "export"
    export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), out, modes=("stream",), formats=("onnx",),
                     precisions=("fp32",), progress=False)
    path = out / "stream_fp32.onnx"
    model = onnx.load(str(path))
    weight = next(i for i in model.graph.initializer if i.name == VELOCITY_WEIGHT)
    values = numpy_helper.to_array(weight).copy()
    values.flat[0] *= 1.01
    weight.CopyFrom(numpy_helper.from_array(values, VELOCITY_WEIGHT))
    set_card(model, dict(card_of(model), precision="int8"))
    onnx.save(model, str(path))
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["artifacts"] = [e for e in manifest["artifacts"] if e["path"] == path.name]
    manifest["artifacts"][0].update(precision="int8", sha256=sha256(path), bytes=path.stat().st_size)
    (out / "manifest.json").write_text(json.dumps(consistent_card(manifest)))

    result = mpx("golden", "verify", out)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    assert "model_card.precision" in result.stderr and "says 'int8'" in result.stderr
    assert "node /joints_net/rnn/LSTM measures fp32" in result.stderr, result.stderr
    with pytest.raises(InputError, match="measures fp32"):
        Runner(path)


def test_the_runtime_reports_the_measured_precision(seeded_exports):
    a = seeded_exports[0]
    assert Runner(a / "stream_fp32.onnx").precision == "fp32"
    fp16 = Runner(a / "stream_fp16.onnx")
    assert fp16.precision == "fp16" and set(fp16.measured.nodes.values()) == {"fp16"}
    assert len(fp16.measured.nodes) == 18  # 10 LSTMs, 5 MatMuls, 3 Gemms


def test_a_manifest_claiming_another_precision_is_refused(seeded_exports, tmp_path):
    out = tmp_path / "export"
    shutil.copytree(seeded_exports[0], out)
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest["artifacts"]:
        if entry["path"] == "stream_fp16.onnx":
            entry["precision"] = "fp32"
        elif entry["precision"] == "fp32":
            entry["precision"] = "int8"
    (out / "manifest.json").write_text(json.dumps(consistent_card(manifest)))
    with pytest.raises(InputError, match=r"artifacts\[stream_fp16.onnx\].precision.*says 'fp32'.*measures fp16"):
        Runner(out, precision="fp32")


# ----- the int8 scheme a card states -----

def _lstm_weight_quantization(model: onnx.ModelProto) -> set[tuple[str, tuple, int]]:
    """(weight dtype, its zero points' distinct values, elements of its scale) of every integer LSTM
    weight, read with the onnx package: DynamicQuantizeLSTM's own inputs, or a QDQ LSTM's DequantizeLinear."""
    init = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    producer = {o: n for n in model.graph.node for o in n.output}
    found = set()
    for node in model.graph.node:
        if node.op_type == "DynamicQuantizeLSTM":
            pairs = [(node.input[1], node.input[8], node.input[9]), (node.input[2], node.input[10], node.input[11])]
        elif node.op_type == "LSTM" and node.input[1] in producer:
            pairs = [tuple(producer[node.input[i]].input) for i in (1, 2)]
        else:
            continue
        for weight, scale, zero in pairs:
            found.add((str(init[weight].dtype), tuple(np.unique(init[zero]).tolist()), int(init[scale].size)))
    return found


def test_the_card_s_int8_scheme_is_what_the_graph_holds(fp32_onnx, tmp_path):
    """The card's int8_scheme is read off the quantized graph. The int8-static card said "per output
    channel" over LSTM weights with one scale per tensor (onnxruntime's QDQ quantizer gives LSTMs no
    per-channel weights); a card edited to claim another scheme (a signed or static one over the dynamic
    uint8 kernels, fp32 cell states, any scheme on an fp32 graph) opened without a word."""
    from reference_runtime.comparator.harness import ImuSequence

    dynamic = onnx_quant.quantize_int8_dynamic(fp32_onnx, tmp_path / "int8.onnx")
    calibration = [ImuSequence("c", sinusoid_imu(30, seed=5, combo="lw_rp_h"), "walk", "lw_rp_h")]
    static = onnx_quant.quantize_int8_static(fp32_onnx, tmp_path / "static.onnx", calibration)
    held_dynamic, held_static = (_lstm_weight_quantization(onnx.load(str(p))) for p in (dynamic, static))
    assert {held[:2] for held in held_dynamic} == {("uint8", (128,))}
    assert min(held[2] for held in held_dynamic) > 2  # a scale per output channel
    assert held_static == {("int8", (0,), 1)}  # one scale per tensor
    scheme_dynamic, scheme_static = (Runner(p).card.raw["int8_scheme"] for p in (dynamic, static))
    assert scheme_dynamic["weights"] == "int8 symmetric per output channel, stored as uint8 with zero point 128"
    assert scheme_static["weights"] == "int8 symmetric, per tensor" and scheme_static["format"] == "QDQ"
    assert "cell_states" not in scheme_static  # a window graph quantizes its cell states
    # zero points written as int32_data instead of raw bytes (as onnx.helper.make_tensor does) read the same
    from reference_runtime.artifacts.precision import measure_artifact

    model = onnx.load(str(static))
    for i, tensor in enumerate(model.graph.initializer):
        if tensor.name.endswith("_zero_point"):
            values = numpy_helper.to_array(tensor)
            model.graph.initializer[i].CopyFrom(helper.make_tensor(tensor.name, tensor.data_type, values.shape,
                                                                   values.flatten().tolist(), raw=False))
    onnx.save(model, str(tmp_path / "typed_zero_points.onnx"))
    assert measure_artifact(tmp_path / "typed_zero_points.onnx").int8_scheme == scheme_static

    def relabelled(path, name, **scheme):
        model = onnx.load(str(path))
        card = card_of(model)
        card["int8_scheme"] = {**card.get("int8_scheme", scheme_dynamic), **scheme}
        set_card(model, card)
        onnx.save(model, str(tmp_path / name))
        return tmp_path / name

    for path, name, claim, field in (
            (static, "per_channel.onnx", {"weights": "int8 symmetric, per output channel"}, "weights"),
            (dynamic, "signed.onnx", {"weights": "int8 symmetric, per output channel"}, "weights"),
            (dynamic, "calibrated.onnx", {"activations": scheme_static["activations"]}, "activations"),
            (static, "fp32_cells.onnx", {"cell_states": "fp32 (every LSTM's initial_c and Y_c)"}, "cell_states"),
            (fp32_onnx, "fp32.onnx", {}, None)):
        with pytest.raises(InputError) as info:
            Runner(relabelled(path, name, **claim))
        assert info.value.field == "model_card.int8_scheme" + (f".{field}" if field else ""), (name, str(info.value))


def test_an_int8_graph_cannot_be_made_to_measure_otherwise(fp32_onnx, tmp_path):
    """Blank node names collapsed every weight-bearing node into one entry: an int8 graph, its card
    relabelled fp32 without its scheme, measured fp32 and stood as the fp32 reference of a budget verdict
    (every figure 0). A zero point defined twice (the initializer onnxruntime runs, and a later Constant
    this reader kept) let an asymmetric graph measure symmetric. An int8 card without its scheme opened."""
    int8 = onnx_quant.quantize_int8_dynamic(fp32_onnx, tmp_path / "int8.onnx")

    def edited(name, edit):
        model = onnx.load(str(int8))
        edit(model)
        onnx.save(model, str(tmp_path / name))
        return tmp_path / name

    def unnamed(model):
        for node in model.graph.node:
            node.name = ""
        card = card_of(model)
        card["precision"] = "fp32"
        del card["int8_scheme"]
        set_card(model, card)

    def zero_point_twice(model):
        zero = next(i for i in model.graph.initializer if i.name.endswith("_zero_point"))
        model.graph.node.append(helper.make_node("Constant", [], [zero.name], value=zero))

    def no_scheme(model):
        card = card_of(model)
        del card["int8_scheme"]
        set_card(model, card)

    for name, edit, field in (("unnamed.onnx", unnamed, "a "),  # "a MatMul node": the first it meets
                              ("twice.onnx", zero_point_twice, "tensor "),
                              ("no_scheme.onnx", no_scheme, "model_card.int8_scheme")):
        with pytest.raises(InputError) as info:
            Runner(edited(name, edit))
        assert info.value.field.startswith(field), (name, str(info.value))


def test_runtime_info_reports_the_measured_precision_and_refuses_a_mixed_card_over_one_precision(fp32_onnx, tmp_path):
    """`reference_runtime info` printed a card's precision, not the measured one; and a "mixed" card whose
    plan keeps every node fp32 opened: it states what was asked for, the graph is fp32 throughout."""
    shown = mpx("info", fp32_onnx, module="reference_runtime")
    assert shown.returncode == 0, shown.stderr
    assert json.loads(shown.stdout)["precision"] == "fp32"
    model = onnx.load(str(fp32_onnx))
    set_card(model, dict(card_of(model), precision="mixed", precision_plan={"nodes": {}}))
    onnx.save(model, str(tmp_path / "mixed.onnx"))
    shown = mpx("info", tmp_path / "mixed.onnx", module="reference_runtime")
    assert shown.returncode == 2 and "field 'model_card.precision'" in shown.stderr and "fp32" in shown.stderr, shown.stderr


def test_a_graph_with_a_subgraph_is_refused(tmp_path):
    """The .ort reader never looked inside If / Loop bodies (an int8 LSTM in a branch was unmeasured), and
    sibling branches may reuse names, so a branch cannot be measured by name: step graphs have no control
    flow, and a graph with a subgraph is refused, as .onnx and as .ort."""
    import onnxruntime as ort

    from reference_runtime.artifacts.precision import measure_artifact

    weight = numpy_helper.from_array(np.ones((4, 4), np.float32), "w")

    def branch(name):
        return helper.make_graph([helper.make_node("MatMul", ["x", "w"], [f"{name}_y"], name=f"{name}_matmul")], name, [],
                                 [helper.make_tensor_value_info(f"{name}_y", onnx.TensorProto.FLOAT, [1, 4])])

    graph = helper.make_graph(
        [helper.make_node("If", ["c"], ["y"], then_branch=branch("then"), else_branch=branch("else"), name="choice")], "g",
        [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 4]),
         helper.make_tensor_value_info("c", onnx.TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4])], [weight])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(tmp_path / "if.onnx"))
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "if.ort")
    options.add_session_config_entry("session.save_model_format", "ORT")
    ort.InferenceSession(str(tmp_path / "if.onnx"), options, providers=["CPUExecutionProvider"])
    for path in (tmp_path / "if.onnx", tmp_path / "if.ort"):
        with pytest.raises(InputError) as info:
            measure_artifact(path)
        assert info.value.field == "node choice" and "subgraph" in info.value.problem, str(info.value)


# ----- plans that lie -----

def test_a_gemm_planned_int8_is_int8_in_the_written_graph(fp32_onnx, tmp_path):
    """quantize_dynamic renames each Gemm before matching node names, so the planned Gemm was left fp32
    (bit-identical outputs) while the card recorded it int8."""
    out = onnx_quant.apply_plan(fp32_onnx, tmp_path / "mixed.onnx", {"nodes": {GEMM: "int8"}})
    model = onnx.load(str(out))
    ops = {n.name: n.op_type for n in model.graph.node}
    assert ops.get(f"{GEMM}_MatMul_quant") == "MatMulInteger", sorted(n for n in ops if "linear2" in n)
    integer = {i.name for i in model.graph.initializer if i.data_type == onnx.TensorProto.UINT8}
    assert integer == {f"{VELOCITY_WEIGHT.replace('velocity', 'pose')}_Transposed_quantized",
                    f"{VELOCITY_WEIGHT.replace('velocity', 'pose')}_Transposed_zero_point"}
    card = card_of(model)
    assert card["node_precision"][GEMM] == "int8"
    assert sum(p == "int8" for p in card["node_precision"].values()) == 1
    imu = sinusoid_imu(40, seed=3, combo="lw_rp_h")
    base, quantized = Runner(fp32_onnx).run(imu), Runner(out).run(imu)
    assert np.abs(base["pose"] - quantized["pose"]).max() > 1e-5  # the pose head's output layer changed


def test_a_plan_entry_that_cannot_be_applied_fails_naming_the_node(fp32_onnx, tmp_path):
    """A Gemm quantize_dynamic cannot rewrite (alpha != 1) stays fp32: the plan entry asking for int8
    fails the quantization, exit 2, naming the node; nothing is written."""
    model = onnx.load(str(fp32_onnx))
    gemm = next(n for n in model.graph.node if n.name == GEMM)
    kept = [a for a in gemm.attribute if a.name != "alpha"]
    del gemm.attribute[:]
    gemm.attribute.extend(kept + [helper.make_attribute("alpha", 1.0000001)])
    source = tmp_path / "stream_fp32.onnx"
    onnx.save(model, str(source))
    plan = json.loads((GOLDEN_DIR / "plans" / "demo_stream_mixed.json").read_text())
    plan["nodes"] = {GEMM: "int8", "/rnn/LSTM": "int8"}
    plan_path = tmp_path / "plan.json"
    plan_path.write_text(json.dumps(plan))
    with pytest.raises(InputError, match=f"nodes.{GEMM}.*planned int8.*fp32"):
        onnx_quant.apply_plan(source, tmp_path / "direct.onnx", load_plan(plan_path))
    result = mpx("quantize", source, "--precision", "mixed", "--plan", plan_path, "--out", tmp_path / "mixed.onnx")
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and GEMM in result.stderr and str(plan_path) in result.stderr
    assert not (tmp_path / "mixed.onnx").exists() and not (tmp_path / "direct.onnx").exists()


def test_a_mixed_plan_with_fp16_and_int8_gemms_exports_and_measures_as_planned(seeded_checkpoint, tmp_path):
    plan = json.loads((GOLDEN_DIR / "plans" / "demo_stream_mixed.json").read_text())
    plan["nodes"] = {GEMM: "int8", "/contact_net/linear2/Gemm": "fp16", "/rnn/LSTM": "int8"}
    plan_path = tmp_path / "plan.json"
    plan_path.write_text(json.dumps(plan))
    out = tmp_path / "export"
    export_artifacts(seeded_checkpoint, default_skeleton(), out, modes=("stream",), formats=("onnx",),
                     precisions=("mixed",), plan_path=plan_path, progress=False)
    for name in ("stream_mixed.onnx", "stream_mixed.ort"):
        runner = Runner(out / name)
        assert runner.precision == "mixed"
        assert {n: p for n, p in runner.measured.nodes.items() if p != "fp32"} == plan["nodes"], name


# ----- what the .ort holds -----

def test_fp16_ort_holds_fp16_weights(seeded_exports):
    """The .ort of the fp16 graph used to be 26.9 MB of fp32 weights (ORT folded its Casts at level "all")."""
    a = seeded_exports[0]
    fp16, fp32 = ort_weight_elements(a / "stream_fp16.ort"), ort_weight_elements(a / "stream_fp32.ort")
    assert fp16["FLOAT16"] >= 0.99 * fp32["FLOAT"], (fp16, fp32)
    assert fp16["FLOAT"] < 0.01 * fp32["FLOAT"], fp16
    assert (a / "stream_fp16.ort").stat().st_size < 0.55 * (a / "stream_fp32.ort").stat().st_size
    imu = sinusoid_imu(40, seed=4, combo="rp")
    got, want = Runner(a / "stream_fp16.ort").run(imu), Runner(a / "stream_fp16.onnx").run(imu)
    assert np.abs(got["pose"] - want["pose"]).max() < 5e-3


def test_two_exports_give_the_same_ort_bytes(seeded_exports):
    """onnxruntime lays out the .ort's kernel type resolver in hash-map order seeded by an address."""
    a, b = seeded_exports
    for name in ("stream_fp32.onnx", "stream_fp32.ort", "stream_fp16.ort"):
        assert sha256(a / name) == sha256(b / name), name


# ----- mpx inspect -----

def test_inspect_refuses_a_forged_card_on_an_identity_graph(fp32_onnx, tmp_path):
    card = card_of(onnx.load(str(fp32_onnx)))
    graph = helper.make_graph([helper.make_node("Identity", ["imu"], ["pose"])], "forged",
                              [helper.make_tensor_value_info("imu", onnx.TensorProto.FLOAT, [1, 60])],
                              [helper.make_tensor_value_info("pose", onnx.TensorProto.FLOAT, [1, 60])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.metadata_props.add(key="model_card", value=json.dumps(card))
    path = tmp_path / "forged.onnx"
    onnx.save(model, str(path))
    result = mpx("inspect", path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "not the step graph its card describes" in result.stderr


def test_inspect_reports_the_measured_precision_and_refuses_a_relabelled_card(seeded_exports, tmp_path):
    result = mpx("inspect", "--json", seeded_exports[0] / "stream_fp16.ort")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["precision"] == "fp16" and set(info["node_precision"].values()) == {"fp16"}
    model = onnx.load(str(seeded_exports[0] / "stream_fp32.onnx"))
    set_card(model, dict(card_of(model), precision="fp16"))
    path = tmp_path / "relabelled.onnx"
    onnx.save(model, str(path))
    result = mpx("inspect", path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "says 'fp16', but node /joints_net/linear1/MatMul measures fp32, not fp16" in result.stderr, result.stderr


# ----- Core ML -----

def relabel_package(src: Path, dst: Path, precision: str) -> Path:
    from coremltools.proto import Model_pb2
    from reference_runtime.backends.coreml_mil import MODEL_FILE

    shutil.copytree(src, dst)
    model = Model_pb2.Model()
    model.ParseFromString((dst / MODEL_FILE).read_bytes())
    card = json.loads(model.description.metadata.userDefined["model_card"])
    model.description.metadata.userDefined["model_card"] = json.dumps(dict(card, precision=precision))
    (dst / MODEL_FILE).write_bytes(model.SerializeToString())
    return dst


def test_coreml_precision_is_measured_from_the_program(seeded_coreml_export, tmp_path):
    from reference_runtime.backends.coreml import CoreMLBackend
    from reference_runtime.backends.coreml_mil import measure_precision

    for target in ("ios17", "ios18"):
        fp32 = seeded_coreml_export / f"stream_fp32_{target}.mlpackage"
        w8 = seeded_coreml_export / f"stream_coreml-w8_{target}.mlpackage"
        assert measure_precision(fp32).precision == "fp32"
        assert measure_precision(w8).precision == "coreml-w8"
        assert CoreMLBackend(w8).precision == "coreml-w8"
        forged = relabel_package(fp32, tmp_path / f"forged_{target}.mlpackage", "coreml-p4")
        with pytest.raises(InputError, match=r"says 'coreml-p4', but the program measures 'fp32' \(op \S+ has fp32 weights\)"):
            CoreMLBackend(forged)
        result = mpx("inspect", forged)
        assert result.returncode == 2 and "Traceback" not in result.stderr and "coreml-p4" in result.stderr
    forged = relabel_package(seeded_coreml_export / "stream_coreml-w8_ios17.mlpackage",
                             tmp_path / "w8_as_fp32.mlpackage", "fp32")
    with pytest.raises(InputError, match="has coreml-w8 weights"):
        CoreMLBackend(forged)


def test_a_package_whose_root_model_is_another_is_refused(seeded_coreml_export, tmp_path):
    """Core ML loads the model Manifest.json names as its root; this runtime reads
    Data/com.apple.CoreML/model.mlmodel. A copy whose root named another model (its weights zeroed)
    was verified, and inspected as fp32, on the file Core ML would not run."""
    from reference_runtime.backends.coreml import CoreMLBackend

    package = tmp_path / "swapped.mlpackage"
    shutil.copytree(seeded_coreml_export / "stream_fp32_ios17.mlpackage", package)
    data = package / "Data" / "com.apple.CoreML"
    shutil.copytree(data, tmp_path / "alt")
    shutil.move(tmp_path / "alt", data / "alt")
    manifest = json.loads((package / "Manifest.json").read_text())
    root = manifest["rootModelIdentifier"]
    manifest["itemInfoEntries"][root]["path"] = "com.apple.CoreML/alt/model.mlmodel"
    (package / "Manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as info:
        CoreMLBackend(package)
    assert info.value.field == "rootModelIdentifier" and "alt/model.mlmodel" in info.value.problem
    result = mpx("inspect", package)
    assert result.returncode == 2 and "rootModelIdentifier" in result.stderr and "Traceback" not in result.stderr


def test_core_ml_compression_starts_from_fp32_and_never_through_a_link(seeded_coreml_export, tmp_path):
    """From a w8 package, quantize --precision coreml-p6 wrote a card saying p6 over w8 weights (exit 0);
    an --out that is a symlink to a package raised rmtree's traceback. Both are exit 2, nothing written."""
    w8 = seeded_coreml_export / "stream_coreml-w8_ios17.mlpackage"
    result = mpx("quantize", w8, "--precision", "coreml-p6", "--out", tmp_path / "p6.mlpackage")
    assert result.returncode == 2 and "measures coreml-w8" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "p6.mlpackage").exists()
    target = tmp_path / "kept.mlpackage"
    shutil.copytree(w8, target)
    (tmp_path / "link.mlpackage").symlink_to(target)
    result = mpx("quantize", seeded_coreml_export / "stream_fp32_ios17.mlpackage", "--precision", "coreml-w8",
                 "--out", tmp_path / "link.mlpackage")
    assert result.returncode == 2 and "symlink" in result.stderr and "Traceback" not in result.stderr
    assert (tmp_path / "link.mlpackage").is_symlink() and (target / "Manifest.json").is_file()
    # nothing is written inside an input package, new files included (they broke its listed hash)
    sequence = GOLDEN_DIR / "sequences" / "walk_rp.npz"
    for module, argv in (("reference_runtime", ("replay", sequence, "--artifact", target, "--out", target / "out.npz")),
                         ("mobileposer_export", ("quantize", target, "--precision", "coreml-w8", "--out",
                                                 target / "Data" / "w8.mlpackage"))):
        result = mpx(*argv, module=module)
        assert result.returncode == 2 and "inside the input package" in result.stderr, result.stderr
    assert not (target / "out.npz").exists() and not (target / "Data" / "w8.mlpackage").exists()


def test_a_manifest_relabelling_a_package_is_refused(seeded_coreml_export, tmp_path):
    """A manifest entry saying fp32 for a w8 package opened as the fp32 artifact (the ONNX entries were
    checked, the packages not)."""
    from reference_runtime.backends.coreml import CoreMLBackend

    export = tmp_path / "export"
    shutil.copytree(seeded_coreml_export, export)
    manifest = json.loads((export / "manifest.json").read_text())
    name = "stream_coreml-w8_ios17.mlpackage"
    next(e for e in manifest["artifacts"] if e["path"] == name)["precision"] = "fp32"
    (export / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as info:
        CoreMLBackend(export / name)
    assert info.value.field == f"artifacts[{name}].precision" and "coreml-w8" in info.value.problem

