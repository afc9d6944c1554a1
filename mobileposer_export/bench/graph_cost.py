"""Multiply-adds per call counted from an ONNX step graph itself, not from its card or the model it came
from: the bench's figure for an artifact (a card can be edited; the graph is what runs).

Every recurrent node (LSTM or onnxruntime's DynamicQuantizeLSTM, either weight layout) costs its steps
times its batch times its stored input and recurrent weights; every product with a stored weight
(MatMul, Gemm, MatMulInteger and the fused dynamic-int8 forms, through a DequantizeLinear or Cast if
the weight is stored quantized) its rows times the weight's size. Products of two activations (the
kinematics' 3 x 3 rotations) are not counted, as the model's own count leaves them out. The step and
row counts are the shapes onnxruntime gives those inputs in one call on zero inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RECURRENT = {"LSTM", "DynamicQuantizeLSTM"}
PRODUCTS = {"MatMul", "Gemm", "MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat", "FusedMatMul"}
WEIGHT_WRAPPERS = {"DequantizeLinear", "Cast"}


def graph_multiply_adds(path) -> int:
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(path))
    graph = model.graph
    sizes = {t.name: int(np.prod(t.dims)) for t in graph.initializer}
    sizes.update({n.output[0]: int(np.prod(next(a.t.dims for a in n.attribute if a.name == "value")))
                  for n in graph.node if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value"})
    producer = {out: node for node in graph.node for out in node.output}

    def stored(name: str) -> int | None:
        """Elements of the weight `name` is, if it is stored (directly or through a dequantization)."""
        if name in sizes:
            return sizes[name]
        node = producer.get(name)
        return stored(node.input[0]) if node is not None and node.op_type in WEIGHT_WRAPPERS else None

    counted = []  # (activation input whose shape gives the steps or rows, weight elements, shape dims used)
    for node in graph.node:
        if node.op_type in RECURRENT:
            weights = [stored(node.input[i]) for i in (1, 2)]
            if None not in weights:
                counted.append((node.input[0], sum(weights), 2))  # steps x batch
        elif node.op_type in PRODUCTS:
            weight = stored(node.input[1]) if len(node.input) > 1 else None
            if weight is not None:
                counted.append((node.input[0], weight, -1))  # every dim but the last: rows
    names = sorted({name for name, _, _ in counted} - {i.name for i in graph.input})
    graph.output.extend(onnx.ValueInfoProto(name=name) for name in names)
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # the graph as stored
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    feed = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], dtype=np.float32)
            for i in session.get_inputs()}
    shapes = {i.name: feed[i.name].shape for i in session.get_inputs()}
    shapes.update(zip(names, (v.shape for v in session.run(names, feed))))
    total = 0
    for name, weight, dims in counted:
        shape = shapes[name]
        total += int(np.prod(shape[:dims] if dims > 0 else shape[:-1])) * weight
    return total


def artifact_multiply_adds(path) -> int | None:
    """graph_multiply_adds of an .onnx artifact; None for an .ort file (the ORT format is not read here)."""
    return graph_multiply_adds(path) if Path(path).suffix.lower() == ".onnx" else None
