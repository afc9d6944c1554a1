"""Quantization: every precision builds, runs in the runtime, and is judged in pose space."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import warnings

import numpy as np
import onnx
import pytest

from reference_runtime.comparator.harness import ImuSequence
from mobileposer_export.export.pipeline import export_artifacts
from mobileposer_export.validation.golden import GOLDEN_DIR
from mobileposer_export.quantize import onnx_quant
from mobileposer_export.quantize.auto_plan import build_auto_plan
from reference_runtime.artifacts.config import load_plan, write_plan
from reference_runtime.comparator.comparison import pose_differences, summarize
from reference_runtime.errors import InputError
from reference_runtime.machine import saturates_u8s8_products
from reference_runtime.runner import Runner
from reference_runtime.body.skeleton import default_skeleton
from test_foundation import sinusoid_imu


@pytest.fixture(scope="module")
def fp32_onnx(tmp_path_factory, seeded_checkpoint):
    out = tmp_path_factory.mktemp("quant") / "export"
    export_artifacts(seeded_checkpoint, default_skeleton(), out, modes=("stream",), formats=("onnx",), progress=False)
    return out / "stream_fp32.onnx"


@pytest.fixture(scope="module")
def sequences():
    return [ImuSequence("a", sinusoid_imu(60, seed=21, combo="lw_rp_h"), "walk", "lw_rp_h"),
            ImuSequence("b", sinusoid_imu(60, seed=22, combo="rp"), "box", "rp")]


def drift(fp32_path, candidate_path, sequences) -> dict:
    base, cand = Runner(fp32_path), Runner(candidate_path)
    return summarize([pose_differences(base.run(s.imu), cand.run(s.imu), base.skeleton) for s in sequences])


def op_types(path) -> set[str]:
    return {n.op_type for n in onnx.load(str(path)).graph.node}


def lstm_weight_scales(path) -> list[tuple[int, ...]]:
    """Shapes of every DynamicQuantizeLSTM's W_scale: (directions, 4 * hidden) when per channel."""
    model = onnx.load(str(path))
    dims = {i.name: tuple(i.dims) for i in model.graph.initializer}
    return [dims[n.input[8]] for n in model.graph.node if n.op_type == "DynamicQuantizeLSTM"]


def test_int8_dynamic_is_small_and_close(fp32_onnx, sequences, tmp_path):
    out = onnx_quant.quantize_int8_dynamic(fp32_onnx, tmp_path / "int8.onnx")
    kinds = op_types(out)
    assert "DynamicQuantizeLSTM" in kinds and "LSTM" not in kinds
    assert "MatMulInteger" not in kinds and "MatMul" in kinds  # the projections stay fp32
    scales = lstm_weight_scales(out)
    assert len(scales) == 10 and all(len(s) == 2 and s[1] > 1 for s in scales)  # per output channel
    assert out.stat().st_size <= 0.30 * fp32_onnx.stat().st_size
    card = Runner(out).card
    assert card.precision == "int8" and card.raw["int8_scheme"]["ops"] == ["LSTM"]
    assert integer_weights(out) == {"uint8"}  # kernels that cannot saturate (the test below)
    d = drift(fp32_onnx, out, sequences)
    assert 0 < d["mean_angle_deg"] < 3.0, d["mean_angle_deg"]


def integer_weights(path) -> set[str]:
    """The element types of every integer kernel's weight and zero point, and checks the zero points:
    128 for uint8 weights."""
    from onnx import numpy_helper

    model = onnx.load(str(path))
    initializers = {i.name: i for i in model.graph.initializer}
    types = set()
    for node in model.graph.node:
        for weight, zero in onnx_quant.INTEGER_WEIGHT_SLOTS.get(node.op_type, ()):
            names = (node.input[weight], node.input[zero])
            types |= {onnx.TensorProto.DataType.Name(initializers[n].data_type).lower() for n in names}
            if initializers[names[0]].data_type == onnx.TensorProto.UINT8:
                assert (numpy_helper.to_array(initializers[names[1]]) == 128).all(), node.name
    return types


def test_uint8_weights_give_the_exact_integer_sums_where_int8_ones_may_saturate():
    """Large activations times large weights of one sign: the sum a.w computed exactly (int64 numpy)
    against onnxruntime's kernel on the stored form. int8 weights go through uint8 x int8 kernels that
    on x86 without VNNI clip each pair of products at int16 (printed: whether this CPU does); the
    stored uint8 form must be exact on every CPU."""
    import onnxruntime as ort

    from mobileposer_export.bench.floor import matmul_integer_model

    rng = np.random.default_rng(5)
    weights = rng.integers(100, 128, (64, 8)).astype(np.int8) * np.where(rng.random(8) < 0.5, 1, -1).astype(np.int8)
    activations = rng.integers(200, 256, (1, 64)).astype(np.uint8)
    exact = activations.astype(np.int64) @ weights.astype(np.int64)
    int8_model = matmul_integer_model(weights, np.zeros(8, np.int8), rows=1)
    stored = onnx.ModelProto()
    stored.CopyFrom(int8_model)
    onnx_quant.store_weights_as_uint8(stored)
    results = {}
    for name, model in (("int8", int8_model), ("uint8", stored)):
        session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
        results[name] = session.run(None, {"a": activations})[0]
    saturated = not np.array_equal(results["int8"], exact)
    print(f"int8 weights on this CPU: {'saturated' if saturated else 'exact'}")
    assert {onnx.TensorProto.DataType.Name(i.data_type) for i in stored.graph.initializer} == {"UINT8"}
    np.testing.assert_array_equal(results["uint8"], exact)
    # the runtime's warning predicts this from the CPU's flags alone
    assert saturates_u8s8_products() == saturated


@pytest.mark.parametrize("flags, saturates", [
    ("fpu sse sse2 ssse3 avx avx2 fma", True),                 # Zen 3, Haswell ... Skylake
    ("fpu sse sse2 avx2 avx512f avx512bw", True),              # AVX-512 without VNNI (Skylake-SP)
    ("fpu sse sse2 avx2 avx512f avx512_vnni", False),          # Cascade Lake, Zen 4
    ("fpu sse sse2 avx2 avx_vnni", False),                     # Alder Lake
])
def test_saturation_is_predicted_from_the_cpu_flags(tmp_path, flags, saturates):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(f"processor\t: 0\nmodel name\t: some x86\nflags\t\t: {flags}\n")
    assert saturates_u8s8_products(cpuinfo) is saturates
    cpuinfo.write_text("processor\t: 0\nFeatures\t: fp asimd asimddp\n")  # Arm: sdot / udot, no VPMADDUBSW
    assert saturates_u8s8_products(cpuinfo) is False
    assert saturates_u8s8_products(tmp_path / "missing") is False


def test_an_old_signed_int8_artifact_is_measured_and_warned_about_where_it_saturates(fp32_onnx, tmp_path):
    """An int8 artifact from before the uint8 storage (signed weights, zero point 0) still runs; its
    signed weights are measured from the graph, and on a CPU that saturates their products opening it
    warns (and `reference_runtime info` lists the warning), naming the file and the fix."""
    from onnx import numpy_helper

    from reference_runtime.artifacts.precision import measure_artifact
    from reference_runtime.backends.onnxruntime import SaturationWarning

    current = onnx_quant.quantize_int8_dynamic(fp32_onnx, tmp_path / "int8.onnx")
    model = onnx.load(str(current))
    initializers = {i.name: i for i in model.graph.initializer}
    for node in model.graph.node:  # back to the old form: int8 values, zero point 0
        for slot in (s for pair in onnx_quant.INTEGER_WEIGHT_SLOTS.get(node.op_type, ()) for s in pair):
            tensor = initializers[node.input[slot]]
            values = numpy_helper.to_array(tensor).astype(np.int16) - 128
            tensor.CopyFrom(numpy_helper.from_array(values.astype(np.int8), tensor.name))
    relabelled = tmp_path / "relabelled_int8.onnx"  # signed weights under a card that says uint8
    onnx.save(model, str(relabelled))
    with pytest.raises(InputError) as info:
        Runner(relabelled)
    assert info.value.field == "model_card.int8_scheme.weights"
    props = {p.key: p for p in model.metadata_props}
    card = json.loads(props["model_card"].value)
    card["int8_scheme"]["weights"] = "int8 symmetric, per output channel"  # what older exports wrote
    props["model_card"].value = json.dumps(card)
    old = tmp_path / "old_int8.onnx"
    onnx.save(model, str(old))
    assert measure_artifact(current).signed_dynamic_weights == 0
    signed = measure_artifact(old).signed_dynamic_weights
    assert signed == measure_artifact(current).weights["uint8"] > 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        Runner(old)
        Runner(current)
    messages = [str(w.message) for w in caught if issubclass(w.category, SaturationWarning)]
    shown = subprocess.run([sys.executable, "-m", "reference_runtime", "info", str(old)],
                           capture_output=True, text=True, check=True)
    info = json.loads(shown.stdout)
    inspected = subprocess.run([sys.executable, "-m", "mobileposer_export", "inspect", str(old)],
                               capture_output=True, text=True, check=True).stdout
    if saturates_u8s8_products():
        assert len(messages) == 1 and str(old) in messages[0] and "--precision int8" in messages[0], messages
        assert info["warnings"] == messages
        assert shown.stderr.splitlines() == [f"warning: {messages[0]}"]  # one line on the command line
        assert f"warning: {messages[0]}" in inspected.splitlines()
    else:
        assert messages == [] and info["warnings"] == [] and shown.stderr == "" and "warning" not in inspected


def test_fp16_keeps_fp32_io_and_stays_close(fp32_onnx, sequences, tmp_path):
    out = onnx_quant.convert_fp16(fp32_onnx, tmp_path / "fp16.onnx")
    model = onnx.load(str(out))
    assert all(i.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for i in model.graph.input)
    assert any(i.data_type == onnx.TensorProto.FLOAT16 for i in model.graph.initializer)
    d = drift(fp32_onnx, out, sequences)
    assert 0 < d["mean_angle_deg"] <= 0.2 and d["contact_agreement"] >= 0.99


def test_int8_static_calibrates_on_step_inputs(fp32_onnx, sequences, tmp_path):
    reader = onnx_quant.StepCalibrationReader(fp32_onnx, sequences, max_frames_per_sequence=20)
    feeds = [reader.get_next() for _ in range(40)]
    assert reader.get_next() is None
    assert feeds[0]["started"][0] == 0 and feeds[1]["started"][0] == 1  # states carried between steps
    assert np.any(feeds[10]["vel_h"] != 0) and feeds[20]["started"][0] == 0  # a reset per sequence
    short = [ImuSequence(s.name, s.imu[:20], s.kind, s.combo) for s in sequences]
    out = onnx_quant.quantize_int8_static(fp32_onnx, tmp_path / "static.onnx", short)
    assert {"QuantizeLinear", "DequantizeLinear"} <= op_types(out)
    model = onnx.load(str(out))
    dequantized = {o for n in model.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    assert any(i in dequantized for n in model.graph.node if n.op_type == "LSTM" for i in n.input)
    assert not any(i in dequantized for n in model.graph.node if n.op_type in ("MatMul", "Gemm") for i in n.input)
    # a window graph keeps its LSTM cell states int8: only the incremental graph's stay fp32
    assert all(n.input[6] in dequantized for n in model.graph.node if n.op_type == "LSTM")
    scheme = Runner(out).card.raw["int8_scheme"]
    assert scheme["format"] == "QDQ" and "cell_states" not in scheme
    result = Runner(out).run(sequences[0].imu)
    assert np.all(np.isfinite(result["pose"]))


def test_plan_applies_per_node_and_rejects_bad_plans(fp32_onnx, tmp_path):
    nodes = onnx_quant.quantizable_nodes(onnx.load(str(fp32_onnx)))
    assert len(nodes) == 18
    lstm = [n for n in nodes if n.endswith("LSTM") or "/LSTM" in n]
    chosen = {lstm[0]: "int8", nodes[0]: "fp32"}
    out = onnx_quant.apply_plan(fp32_onnx, tmp_path / "mixed.onnx", {"nodes": chosen})
    model = onnx.load(str(out))
    kinds = [n.op_type for n in model.graph.node]
    assert kinds.count("DynamicQuantizeLSTM") == 1 and kinds.count("LSTM") == sum(1 for n in nodes if "LSTM" in n) - 1
    assert lstm_weight_scales(out)[0][1] > 1  # plans quantize per channel too
    linear = onnx_quant.apply_plan(fp32_onnx, tmp_path / "linear.onnx", {"nodes": {nodes[0]: "int8"}})
    assert op_types(linear) >= {"MatMulInteger"} and "DynamicQuantizeLSTM" not in op_types(linear)
    assert Runner(out).card.raw["precision_plan"]["nodes"] == chosen
    with pytest.raises(InputError, match="not quantizable"):
        onnx_quant.apply_plan(fp32_onnx, tmp_path / "x.onnx", {"nodes": {"/nope": "int8"}})
    assert not (tmp_path / "x.onnx").exists()
    # a plan keeping every node fp32 made a card saying mixed over the fp32 graph
    with pytest.raises(InputError, match="every weight-bearing node fp32") as info:
        onnx_quant.apply_plan(fp32_onnx, tmp_path / "one.onnx", {"nodes": {}})
    assert info.value.field == "nodes" and not (tmp_path / "one.onnx").exists()


def test_plan_op_type_and_default_rules_reach_the_graph_and_its_card(fp32_onnx, tmp_path):
    """Node name, then op type, then the global default, as coremltools' OptimizationConfig resolves."""
    nodes = onnx_quant.quantizable_nodes(onnx.load(str(fp32_onnx)))
    lstm = [n for n in nodes if "LSTM" in n]
    kept = lstm[0]
    out = onnx_quant.apply_plan(fp32_onnx, tmp_path / "rules.onnx",
                                {"nodes": {kept: "fp32"}, "op_types": {"LSTM": "int8"}, "default": "fp32"})
    runner = Runner(out)  # opening checks the card's plan against the measured graph
    assert {n for n, p in runner.measured.nodes.items() if p == "int8"} == set(lstm) - {kept}
    assert runner.measured.nodes[kept] == "fp32" and runner.precision == "mixed"
    assert runner.card.raw["precision_plan"]["nodes"] == {kept: "fp32", **{n: "int8" for n in lstm if n != kept}}


def test_plan_mixes_fp16_and_int8_in_one_graph(fp32_onnx, sequences, tmp_path):
    nodes = onnx_quant.quantizable_nodes(onnx.load(str(fp32_onnx)))
    plan = {n: ("fp16" if n.startswith("/pose_net") else "int8" if "LSTM" in n else "fp32") for n in nodes}
    out = onnx_quant.apply_plan(fp32_onnx, tmp_path / "three.onnx", {"nodes": plan})
    model = onnx.load(str(out))
    assert op_types(out) >= {"DynamicQuantizeLSTM", "LSTM"}  # int8 elsewhere, fp16 pose-net LSTMs
    weight_types = {i.name: i.data_type for i in model.graph.initializer}
    by_name = {n.name: n for n in model.graph.node}
    planned_fp16 = [by_name.get(name, by_name.get(f"{name}_MatMul")) for name, p in plan.items() if p == "fp16"]
    assert all(n is not None and weight_types[n.input[1]] == onnx.TensorProto.FLOAT16 for n in planned_fp16)
    assert all(weight_types[n.input[1]] != onnx.TensorProto.FLOAT16 for n in model.graph.node
               if plan.get(n.name) == "fp32")
    # the quantizer's int32 -> float Cast must not become fp16 (it overflowed: joints off by ~1 m)
    base, mixed = Runner(fp32_onnx).run(sequences[0].imu), Runner(out).run(sequences[0].imu)
    assert np.abs(base["joints"] - mixed["joints"]).max() < 0.05
    d = summarize([pose_differences(base, mixed, default_skeleton())])
    assert 0 < d["mean_angle_deg"] < 1.0


def test_auto_plan_meets_budget_and_reapplies_deterministically(fp32_onnx, tmp_path):
    calib = [ImuSequence("c", sinusoid_imu(30, seed=31, combo="lw_rp_h"), "walk", "lw_rp_h")]
    limits = {"mean_angle_deg_max": 0.3, "contact_agreement_min": 0.99, "contact_logits_mean_abs_max": 0.05}
    built, timing = build_auto_plan(fp32_onnx, calib, limits)
    path = write_plan(tmp_path / "plan.json", built)
    plan = json.loads(path.read_text())
    assert all("contact_logits_mean_abs" in s for s in plan["sensitivity"].values())  # tensor budgets are measured
    assert plan["measured"]["contact_logits_mean_abs"] <= 0.05 * plan["margin"]
    assert set(timing["network_p50_ms"]) == set(plan["search"]) and timing["chosen"] in plan["search"]
    assert set(plan["nodes"].values()) <= {"int8", "fp32"}
    assert any(p == "int8" for p in plan["nodes"].values())
    assert plan["measured"]["mean_angle_deg"] <= 0.3
    first = onnx_quant.apply_plan(fp32_onnx, tmp_path / "m1.onnx", load_plan(path))
    second = onnx_quant.apply_plan(fp32_onnx, tmp_path / "m2.onnx", load_plan(path))
    assert hashlib.sha256(first.read_bytes()).digest() == hashlib.sha256(second.read_bytes()).digest()
    # measured independently of the search: the re-applied plan meets the budget on the same data
    assert drift(fp32_onnx, first, calib)["mean_angle_deg"] <= 0.3
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"nodes": {}}))
    with pytest.raises(InputError, match="format"):
        load_plan(bad)
    bad.write_text(json.dumps(dict(plan, format_version=1)))  # a per-tensor plan would not reproduce
    with pytest.raises(InputError, match="format_version.*mpx quantize --auto"):
        load_plan(bad)


def test_compare_cli_exit_codes_against_a_perturbed_artifact(fp32_onnx, sequences, tmp_path):
    seq = tmp_path / "walk.npz"
    np.savez(seq, imu=sequences[0].imu, kind=np.array("walk"))
    model = onnx.load(str(fp32_onnx))
    weight = next(i for i in model.graph.initializer if i.name == "pose_net.linear2.weight")
    values = onnx.numpy_helper.to_array(weight).copy()
    values += np.random.default_rng(1).normal(scale=0.05, size=values.shape).astype(np.float32)
    weight.CopyFrom(onnx.numpy_helper.from_array(values, weight.name))
    perturbed = tmp_path / "perturbed.onnx"
    onnx.save(model, str(perturbed))

    def compare(b):
        proc = subprocess.run([sys.executable, "-m", "mobileposer_export", "compare", str(fp32_onnx), str(b),
                               "--sequences", str(seq), "--budget", str(GOLDEN_DIR / "budgets.toml"), "--json"],
                              capture_output=True, text=True)
        return proc.returncode, json.loads(proc.stdout) if proc.stdout.strip() else proc.stderr

    code, error = compare(fp32_onnx)
    assert code == 2 and "same model as A" in error  # against itself anything meets a budget
    code, report = compare(perturbed)
    assert code == 1 and not report["passed"] and report["budget"]["section"] == "accuracy.fp32"
    checks = {c["metric"]: c["passed"] for c in report["budget"]["checks"]}
    assert not checks["pose_max_abs"] and not checks["mean_angle_deg"]
    assert checks["joints_max_abs"] and checks["contact_logits_max_abs"]  # only the pose head moved


def test_quantize_cli_auto_plan_then_mixed_export(fp32_onnx, tmp_path):
    seq = tmp_path / "calib.npz"
    np.savez(seq, imu=sinusoid_imu(30, seed=41, combo="rp_h"), kind=np.array("walk"))
    budget = tmp_path / "budgets.toml"
    budget.write_text("[accuracy.mixed]\nmean_angle_deg_max = 0.3\ncontact_logits_mean_abs_max = 0.05\n")
    plan, mixed = tmp_path / "plan.json", tmp_path / "stream_mixed.onnx"

    def mpx(*args):
        return subprocess.run([sys.executable, "-m", "mobileposer_export", "quantize", str(fp32_onnx), *map(str, args)],
                              capture_output=True, text=True)

    proc = mpx("--auto", "--budget", budget, "--sequences", seq, "--out", plan)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "layers int8" in proc.stdout and load_plan(plan).provenance["budget"]["contact_logits_mean_abs_max"] == 0.05
    proc = mpx("--precision", "mixed", "--plan", plan, "--out", mixed)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert Runner(mixed).card.raw["precision_plan"]["nodes"] == load_plan(plan).nodes
    proc = mpx("--precision", "mixed", "--out", tmp_path / "none.onnx")
    assert proc.returncode == 2 and "--plan" in proc.stderr and not (tmp_path / "none.onnx").exists()


def _optimal_sse(values: np.ndarray, entries: int) -> float:
    """The least squared error of any partition of sorted `values` into `entries` runs (exact dynamic
    programming, O(entries n^2)): an independent optimum for small arrays."""
    ordered = np.sort(values).astype(np.float64)
    n = len(ordered)
    s1, s2 = np.concatenate(([0.0], np.cumsum(ordered))), np.concatenate(([0.0], np.cumsum(ordered ** 2)))

    def cost(i, j):  # the run ordered[i:j] around its mean
        return s2[j] - s2[i] - (s1[j] - s1[i]) ** 2 / (j - i)
    best = np.array([cost(0, j) if j else 0.0 for j in range(n + 1)])
    for _ in range(entries - 1):
        best = np.array([min(best[i] + cost(i, j) for i in range(j)) if j else 0.0 for j in range(n + 1)])
    return float(best[n])


@pytest.mark.parametrize("seed", range(8))
def test_palette_is_near_the_optimal_one_dimensional_kmeans(seed):
    """The Core ML palettization's lut_function on heavy-tailed weights: every value maps to its nearest
    entry, and the squared error is within 10% of the exact optimum (a local optimum, like the
    scikit-learn k-means coremltools runs: 1.00-1.11 times the optimum on these seeds, ours 1.00-1.06);
    a tensor with few values keeps them."""
    from mobileposer_export.quantize.coreml_quant import kmeans_palette

    values = (np.random.default_rng(seed).standard_t(3, (12, 10)) * 0.1).astype(np.float32)
    lut, indices = kmeans_palette(2)(values)
    assert lut.shape == (4,) and indices.shape == (values.size,) and indices.dtype == np.uint8
    nearest = np.abs(values.reshape(-1, 1) - lut.reshape(1, -1)).argmin(axis=1)
    np.testing.assert_array_equal(lut[indices], lut[nearest])
    sse = float(((lut[indices].astype(np.float64) - values.reshape(-1)) ** 2).sum())
    assert sse <= 1.10 * _optimal_sse(values.reshape(-1), 4)
    few = np.array([0.5, -0.25, 0.5, 0.125], dtype=np.float32)
    lut, indices = kmeans_palette(4)(few)
    np.testing.assert_array_equal(lut[indices], few)


@pytest.mark.parametrize("precision", ["fp16", "int8-static"])
def test_a_source_that_is_not_fp32_is_refused(fp32_onnx, tmp_path, capsys, precision):
    """The quantizers start from fp32: from an int8 graph they wrote a graph its card mislabelled (fp16
    over int8 kernels, which onnxruntime cannot load) and exited 0. int8 from int8 re-stores the weights."""
    from mobileposer_export.cli import main

    int8 = onnx_quant.quantize_int8_dynamic(fp32_onnx, tmp_path / "int8.onnx")
    with pytest.raises(SystemExit) as exc:
        main(["quantize", str(int8), "--precision", precision, "--out", str(tmp_path / "out.onnx")])
    assert exc.value.code == 2 and not (tmp_path / "out.onnx").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(int8) in err[0] and "measures int8" in err[0], err
    with pytest.raises(SystemExit) as exc:
        main(["quantize", str(int8), "--precision", "int8", "--out", str(tmp_path / "again.onnx")])
    assert exc.value.code in (0, None)
    assert Runner(tmp_path / "again.onnx").precision == "int8"
