"""The compute floor of a configuration: its multiply-adds per frame over the throughput of a plain matrix
product on this machine (issue 15's targets table).

The product has LSTM-like sizes: a window of 45 rows times a layer's four gates (inputs 512 -> 4 x 256),
the shape of the window graphs' batched input projections. fp32 is timed with torch.mm; int8 with
onnxruntime's MatMulInteger (uint8 x uint8 with a weight zero point -> int32), the integer kernel the
int8 artifacts' dynamic quantization runs on (their weights are stored as uint8:
quantize.onnx_quant.store_weights_as_uint8). The best of a few fixed-length repeats is kept: a floor
should be the machine at its fastest, and the repeats have a fixed iteration count (no time limit).

A second floor counts bytes instead of multiply-adds: every weight is used every frame, so a frame
reads at least the artifact's stored weights once. A one-row product (torch.mv in fp32, MatMulInteger
on one row in int8) over a weight matrix of the model's size measures how fast this machine streams
weights into a product when nothing is batched, as the recurrent steps of a step graph are not.
"""

from __future__ import annotations

import time

import numpy as np

MATMUL_SHAPE = (45, 512, 1024)  # rows (window frames), inner (layer input), columns (4 gates x 256)
# the weights a one-row product streams: the demo model's size (6.7 M weights), beyond any core's L2
STREAM_SHAPE = (6656, 1024)
# bytes per stored element of every dtype the precision reader names (artifacts.precision.DTYPES) but strings
DTYPE_BYTES = {"fp32": 4, "fp16": 2, "bf16": 2, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2, "int32": 4,
               "uint32": 4, "int64": 8, "uint64": 8, "fp64": 8, "bool": 1, "int4": 0.5, "uint4": 0.5}
ITERATIONS = 200
REPEATS = 5


def _best_seconds(call, iterations: int = ITERATIONS, repeats: int = REPEATS) -> float:
    call()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(iterations):
            call()
        best = min(best, (time.perf_counter() - start) / iterations)
    return best


def matmul_integer_model(weights: np.ndarray, zero_point: np.ndarray, rows: int):
    """One MatMulInteger (uint8 activations of `rows` rows times `weights` with `zero_point` -> int32)."""
    from onnx import TensorProto, helper, numpy_helper

    inner, cols = weights.shape
    graph = helper.make_graph([helper.make_node("MatMulInteger", ["a", "b", "", "b_zero"], ["y"], name="product")],
                              "int8_matmul", [helper.make_tensor_value_info("a", TensorProto.UINT8, [rows, inner])],
                              [helper.make_tensor_value_info("y", TensorProto.INT32, [rows, cols])],
                              [numpy_helper.from_array(weights, "b"), numpy_helper.from_array(zero_point, "b_zero")])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])


def _int8_session(threads: int, rows: int, inner: int, cols: int):
    import onnxruntime as ort

    from mobileposer_export.quantize.onnx_quant import store_weights_as_uint8

    weights = np.random.default_rng(0).integers(-127, 128, (inner, cols)).astype(np.int8)
    model = matmul_integer_model(weights, np.int8(0), rows)
    store_weights_as_uint8(model)  # as the artifacts store them: the kernel they run
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def _measure_streaming(threads: int, shape: tuple[int, int]) -> tuple[float, float]:
    """(fp32, int8) seconds of one one-row product over a (inner, cols) weight matrix at `threads`."""
    import torch

    inner, cols = shape
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(0)
        weights, row = torch.randn(cols, inner, generator=generator), torch.randn(inner, generator=generator)
        fp32 = _best_seconds(lambda: torch.mv(weights, row), iterations=20)
    finally:
        torch.set_num_threads(previous)
    session = _int8_session(threads, 1, inner, cols)
    feed = {"a": np.random.default_rng(1).integers(0, 256, (1, inner)).astype(np.uint8)}
    return fp32, _best_seconds(lambda: session.run(None, feed), iterations=20)


def _measure(threads: int, shape: tuple[int, int, int]) -> tuple[float, float]:
    """(fp32, int8) seconds of one product at exactly `threads`."""
    import torch

    rows, inner, cols = shape
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(0)
        a, b = torch.randn(rows, inner, generator=generator), torch.randn(inner, cols, generator=generator)
        fp32 = _best_seconds(lambda: torch.mm(a, b))
    finally:
        torch.set_num_threads(previous)
    session = _int8_session(threads, rows, inner, cols)
    feed = {"a": np.random.default_rng(1).integers(0, 256, (rows, inner)).astype(np.uint8)}
    return fp32, _best_seconds(lambda: session.run(None, feed))


def matmul_throughput(threads: int, shape: tuple[int, int, int] = MATMUL_SHAPE) -> dict:
    """GFLOP/s (fp32, torch.mm) and GOP/s (int8, onnxruntime MatMulInteger) available at `threads`;
    one multiply-add counts as two operations. Each is the best measured at 1..threads threads: `threads`
    can always do what fewer do, and on a loaded machine more threads can be slower (a preempted thread
    stalls the others), which would raise the floor above what the configs achieve."""
    rows, inner, cols = shape
    operations = 2.0 * rows * inner * cols
    measured = {k: _measure(k, shape) for k in range(1, threads + 1)}
    fp32_at = min(measured, key=lambda k: measured[k][0])
    int8_at = min(measured, key=lambda k: measured[k][1])
    return {"threads": threads, "shape": list(shape),
            "fp32_gflops": operations / measured[fp32_at][0] / 1e9, "fp32_best_at_threads": fp32_at,
            "int8_gops": operations / measured[int8_at][1] / 1e9, "int8_best_at_threads": int8_at,
            "fp32_kernel": "torch.mm", "int8_kernel": "onnxruntime MatMulInteger"}


def weight_streaming(threads: int, shape: tuple[int, int] = STREAM_SHAPE) -> dict:
    """GB/s of weights a one-row product reads (fp32 torch.mv, int8 onnxruntime MatMulInteger), the best
    at 1..threads threads as in matmul_throughput."""
    inner, cols = shape
    measured = {k: _measure_streaming(k, shape) for k in range(1, threads + 1)}
    fp32_at = min(measured, key=lambda k: measured[k][0])
    int8_at = min(measured, key=lambda k: measured[k][1])
    return {"threads": threads, "shape": list(shape),
            "fp32_gb_per_s": 4.0 * inner * cols / measured[fp32_at][0] / 1e9, "fp32_best_at_threads": fp32_at,
            "int8_gb_per_s": 1.0 * inner * cols / measured[int8_at][1] / 1e9, "int8_best_at_threads": int8_at,
            "fp32_kernel": "torch.mv", "int8_kernel": "onnxruntime MatMulInteger, one row"}


def weight_floor_ms(weights: dict[str, int], streaming: dict) -> float:
    """Milliseconds reading stored weights (elements per dtype) once takes at the measured streaming rates:
    weights of 8 bits or fewer at the int8 product's, every other dtype at the fp32 product's."""
    seconds = 0.0
    for dtype, elements in weights.items():
        if dtype not in DTYPE_BYTES:  # a floor from a guessed size would be a made-up figure
            raise ValueError(f"weights stored as {dtype}: no size known for a floor")
        size = DTYPE_BYTES[dtype] * elements
        rate = streaming["int8_gb_per_s"] if DTYPE_BYTES[dtype] <= 1 else streaming["fp32_gb_per_s"]
        seconds += size / (rate * 1e9)
    return seconds * 1000.0


def floor_ms(multiply_adds: int, giga_ops_per_s: float) -> float:
    """Milliseconds a frame's multiply-adds take at the measured throughput (2 operations each)."""
    return 2.0 * multiply_adds / (giga_ops_per_s * 1e9) * 1000.0
