"""mpx bench: incremental rows, several thread counts each against its own baseline, multiply-adds and floors.

One short run (3 timed frames) of the default path, which exports every configuration now."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reference_runtime.comparator.latency import interleaved_samples

from mobileposer_export.cli import main
from mobileposer_export.defaults import DEMO_CHECKPOINT


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> dict:
    if not DEMO_CHECKPOINT.is_file():
        pytest.skip("the demo checkpoint is missing")
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    try:
        # a turn longer than the run is the run: recorded as 3 timed + 30 warm-up frames
        main(["bench", "--threads", "1,2", "--frames", "3", "--burst", "1000", "--no-memory", "--json", str(out)])
    except SystemExit as exc:
        assert not exc.code, f"mpx bench exited {exc.code}"
    return json.loads(out.read_text())


def test_incremental_rows_are_labelled(bench):
    assert bench["burst_frames"] == 33 == bench["frames"] + bench["warmup_frames"]
    incremental = [c for c in bench["configs"] if c["mode"] == "incremental"]
    onnx = {(c["precision"], c["physics"], c["threads"]) for c in incremental if c["backend"] == "onnxruntime"}
    assert {("fp32", physics, threads) for physics in (False, True) for threads in (1, 2)} <= onnx
    eager = [c for c in incremental if c["backend"] == "torch"]
    assert sorted(c["threads"] for c in eager) == [1, 2]
    assert all(c["lookahead"] == 4 and "incremental" in c["name"] for c in incremental)
    assert all("lookahead" not in c for c in bench["configs"] if c["mode"] != "incremental")
    # int8 incremental runs, or the report says why it was left out
    if not any(p == "int8" for p, _, _ in onnx):
        assert any("int8-incremental" in s for s in bench["skipped"])


def test_a_p99_of_a_few_frames_gets_no_verdict(bench):
    """3 timed frames said "ok" against the 60 Hz budget: a p99 of fewer than 100 frames is no p99."""
    from reference_runtime.comparator.latency import P99_MIN_FRAMES, p99_within

    assert bench["frames"] < P99_MIN_FRAMES and {c["within_budget"] for c in bench["configs"]} == {None}
    assert p99_within(P99_MIN_FRAMES - 1, 99.0, 16.7) is None
    assert p99_within(P99_MIN_FRAMES, 99.0, 16.7) is False and p99_within(P99_MIN_FRAMES, 1.0, 16.7) is True


def test_each_thread_count_is_compared_with_its_own_baseline(bench):
    baselines = {b["threads"]: b for b in bench["baselines"]}
    assert sorted(baselines) == [1, 2] and bench["machine"]["threads"] == [1, 2]
    for c in bench["configs"]:
        assert c["threads"] in (1, 2)
        expected = baselines[c["threads"]]["p50_ms"] / c["stages"]["total"]["p50_ms"]
        assert c["speedup_vs_baseline_p50"] == pytest.approx(expected, rel=1e-12), c["name"]
    # the same configurations at both thread counts
    names = {t: sorted(c["name"] for c in bench["configs"] if c["threads"] == t) for t in (1, 2)}
    assert names[1] == names[2]


def test_multiply_adds_and_floors(bench):
    # counted from each graph, not from its card (whose `pruned` can be edited)
    assert {c["multiply_adds_source"] for c in bench["configs"] if c["backend"] == "onnxruntime"} == {"graph"}
    rates = {r["threads"]: r for r in bench["machine"]["matmul"]}
    assert sorted(rates) == [1, 2]
    assert all(1 < r["fp32_gflops"] < 1e5 and 1 < r["int8_gops"] < 1e6 for r in rates.values())
    for c in bench["configs"] + bench["baselines"]:
        assert c["multiply_adds"] > 0
        # a floor is below what is measured (all the other work is on top of the products)
        measured = c["stages"]["total"]["p50_ms"] if "stages" in c else c["p50_ms"]
        assert 0 < c["floor_ms"] < measured, c["name"]
    by_name = {(c["name"], c["threads"]): c for c in bench["configs"]}
    stream, incremental = by_name[("onnx-fp32-stream", 1)], by_name[("onnx-fp32-incremental-L4", 1)]
    assert incremental["multiply_adds"] * 5 < stream["multiply_adds"]  # 2 x 5 steps a layer instead of up to 90
    int8 = by_name[("onnx-int8-stream", 1)]
    assert int8["floor_basis"] == "int8 matmul" and stream["floor_basis"] == "fp32 matmul"
    assert int8["multiply_adds"] == stream["multiply_adds"] and int8["floor_ms"] < stream["floor_ms"]


def test_weight_floors_count_what_each_graph_stores(bench):
    """Every weight is read each frame: the weight floor follows the stored bytes, measured from the artifact."""
    from mobileposer_export.model.checkpoints import load_checkpoint

    streaming = {r["threads"]: r["streaming"] for r in bench["machine"]["matmul"]}
    assert all(0.1 < s["fp32_gb_per_s"] < 1e4 and 0.1 < s["int8_gb_per_s"] < 1e4 for s in streaming.values())
    for c in bench["configs"] + bench["baselines"]:
        measured = c["stages"]["total"]["p50_ms"] if "stages" in c else c["p50_ms"]
        assert 0 < c["weight_floor_ms"] < measured, c["name"]
    by_name = {(c["name"], c["threads"]): c for c in bench["configs"]}
    fp32, int8 = by_name[("onnx-fp32-stream", 1)], by_name[("onnx-int8-stream", 1)]
    # the torch model's weight matrices, counted independently of the ONNX reader
    matrices = sum(p.numel() for p in load_checkpoint(DEMO_CHECKPOINT).build_model().parameters() if p.dim() >= 2)
    assert set(fp32["weights"]) == {"fp32"} and fp32["weights"]["fp32"] >= matrices
    # int8 stores the LSTMs' weights in one byte (as uint8 + 128); the projections stay fp32
    assert int8["weights"]["uint8"] > 0.9 * sum(int8["weights"].values())
    assert int8["weight_floor_ms"] < fp32["weight_floor_ms"]


@pytest.mark.parametrize("burst", [1, 3])
def test_engines_take_turns_of_burst_frames(burst):
    """--burst N: each engine runs N frames in a row, in input order, then the next engine; the
    warm-up frames are run but not timed."""
    calls = []

    def stepper(name):
        return lambda frame: calls.append((name, int(frame[0]))) or {"total": 1e-3}
    imu = np.arange(7, dtype=np.float32)[:, None]
    samples = interleaved_samples(imu, {"a": stepper("a"), "b": stepper("b")}, warmup_frames=2, burst=burst)
    turns = [range(start, min(start + burst, 7)) for start in range(0, 7, burst)]
    assert calls == [(name, i) for turn in turns for name in "ab" for i in turn]
    assert {name: len(s["total"]) for name, s in samples.items()} == {"a": 5, "b": 5}


def test_a_burst_below_one_frame_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--burst", "0", "--no-memory"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--burst" in err[0] and "at least 1" in err[0], err


def test_the_weight_floor_knows_each_stored_size_or_refuses():
    """Bytes per element from the dtype (an unknown one was counted as 4 bytes: a made-up floor)."""
    from mobileposer_export.bench.floor import weight_floor_ms

    rates = {"fp32_gb_per_s": 10.0, "int8_gb_per_s": 20.0}
    assert weight_floor_ms({"fp16": 10_000_000}, rates) == pytest.approx(2.0)    # 20 MB at 10 GB/s
    assert weight_floor_ms({"uint8": 10_000_000}, rates) == pytest.approx(0.5)   # 10 MB at 20 GB/s
    assert weight_floor_ms({"int4": 10_000_000}, rates) == pytest.approx(0.25)   # 5 MB at the 8-bit rate
    with pytest.raises(ValueError, match="type99"):
        weight_floor_ms({"type99": 1}, rates)


def test_weight_reads_count_each_node_and_each_recurrent_step(tmp_path):
    """Counted by hand on a small graph: two LSTM nodes sharing their weights, run over 1 and 4 steps (as
    the incremental graph's forward directions are), a product with an fp32 weight and one with a uint8
    weight behind a DequantizeLinear."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from mobileposer_export.bench.graph_cost import graph_costs

    hidden, inputs = 3, 8
    weights = [numpy_helper.from_array(np.zeros((1, 4 * hidden, inputs), np.float32), "W"),   # 96
               numpy_helper.from_array(np.zeros((1, 4 * hidden, hidden), np.float32), "R"),   # 36
               numpy_helper.from_array(np.zeros((hidden, 5), np.float32), "M"),               # 15
               numpy_helper.from_array(np.zeros((hidden, 2), np.uint8), "Q"),                 # 6
               numpy_helper.from_array(np.array(0.1, np.float32), "scale"),
               numpy_helper.from_array(np.array(128, np.uint8), "zero")]
    nodes = [helper.make_node("LSTM", ["x1", "W", "R"], ["y1", "h1"], hidden_size=hidden),
             helper.make_node("LSTM", ["x4", "W", "R"], ["y4", "h4"], hidden_size=hidden),
             helper.make_node("MatMul", ["h4", "M"], ["m"]),
             helper.make_node("DequantizeLinear", ["Q", "scale", "zero"], ["q"]),
             helper.make_node("MatMul", ["h1", "q"], ["n"])]
    graph = helper.make_graph(
        nodes, "reads", [helper.make_tensor_value_info("x1", TensorProto.FLOAT, [1, 1, inputs]),
                         helper.make_tensor_value_info("x4", TensorProto.FLOAT, [4, 1, inputs])],
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, None) for name in ("y1", "y4", "m", "n")], weights)
    path = tmp_path / "reads.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 14)]), path)
    costs = graph_costs(path)
    assert costs.weight_reads == {"fp32": 2 * 96 + (1 + 4) * 36 + 15, "uint8": 6}
    assert costs.multiply_adds == (1 + 4) * (96 + 36) + 15 + 6  # each product over one row: a final hidden state


def test_the_step_floor_reads_recurrent_weights_once_per_step(bench):
    """A 45-frame window graph reads each recurrent weight 45 times per call, the incremental graph 1-5
    times: a floor that reads every weight once hides what bounds the fp32 graphs."""
    by_name = {(c["name"], c["threads"]): c for c in bench["configs"]}
    for c in bench["configs"]:
        if c["backend"] == "onnxruntime":
            assert c["weight_step_floor_ms"] > c["weight_floor_ms"], c["name"]
            assert sum(c["weight_reads"].values()) > sum(c["weights"].values()), c["name"]
    ratio = {name: by_name[(name, 1)]["weight_step_floor_ms"] / by_name[(name, 1)]["weight_floor_ms"]
             for name in ("onnx-fp32-stream", "onnx-fp32-incremental-L4")}
    assert ratio["onnx-fp32-stream"] > 5 and 1 < ratio["onnx-fp32-incremental-L4"] < 3, ratio
