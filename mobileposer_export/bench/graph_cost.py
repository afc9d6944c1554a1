"""Multiply-adds and weight reads per call counted from an ONNX step graph itself, not from its card or
the model it came from: the bench's figures for an artifact (a card can be edited; the graph is what runs).

Every recurrent node (LSTM or onnxruntime's DynamicQuantizeLSTM, either weight layout) costs its steps
times its batch times its stored input and recurrent weights; every product with a stored weight
(MatMul, Gemm, MatMulInteger and the fused dynamic-int8 forms, through a DequantizeLinear or Cast if
the weight is stored quantized) its rows times the weight's size. Products of two activations (the
kinematics' 3 x 3 rotations) are not counted, as the model's own count leaves them out. The step and
row counts are the shapes onnxruntime gives those inputs in one call on zero inputs.

Weight reads: a recurrent node's steps run one after another, each multiplying the hidden state with
the recurrent weights, so a call reads those once per step (its input weights once, for all steps in
one product), and every node reads its own weights, shared or not: what bounds a step graph whose
recurrent weights do not fit a core's cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.precision import DTYPES

RECURRENT = {"LSTM", "DynamicQuantizeLSTM"}
PRODUCTS = {"MatMul", "Gemm", "MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat", "FusedMatMul"}
WEIGHT_WRAPPERS = {"DequantizeLinear", "Cast"}


class _GraphCounts:
    """An ONNX graph's stored weights (elements and dtype, through a dequantization or cast) and the
    shapes onnxruntime gives the activations that multiply them."""

    def __init__(self, path):
        import onnx

        self.model = onnx.load(str(path))
        graph = self.model.graph
        self.stored_weights = {t.name: (int(np.prod(t.dims)), DTYPES.get(t.data_type, str(t.data_type)))
                               for t in graph.initializer}
        for node in graph.node:
            if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
                value = node.attribute[0].t
                self.stored_weights[node.output[0]] = (int(np.prod(value.dims)), DTYPES.get(value.data_type, str(value.data_type)))
        self.producer = {out: node for node in graph.node for out in node.output}

    def stored(self, name: str) -> tuple[int, str] | None:
        """(elements, stored dtype) of the weight `name` is, if it is stored (directly or dequantized)."""
        if name in self.stored_weights:
            return self.stored_weights[name]
        node = self.producer.get(name)
        return self.stored(node.input[0]) if node is not None and node.op_type in WEIGHT_WRAPPERS else None

    def shapes(self, names) -> dict[str, tuple[int, ...]]:
        import onnx
        import onnxruntime as ort

        graph = self.model.graph
        inner = sorted(set(names) - {i.name for i in graph.input})
        graph.output.extend(onnx.ValueInfoProto(name=name) for name in inner)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # the graph as stored
        options.intra_op_num_threads = 1
        session = ort.InferenceSession(self.model.SerializeToString(), options, providers=["CPUExecutionProvider"])
        feed = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], dtype=np.float32)
                for i in session.get_inputs()}
        found = {i.name: feed[i.name].shape for i in session.get_inputs()}
        found.update(zip(inner, (v.shape for v in session.run(inner, feed))))
        return found

    def recurrent_nodes(self):
        """(node, input weight, recurrent weight) of every recurrent node whose weights are stored."""
        for node in self.model.graph.node:
            if node.op_type in RECURRENT:
                weights = [self.stored(node.input[i]) for i in (1, 2)]
                if None not in weights:
                    yield node, weights[0], weights[1]


def _steps_and_batch(node, shape) -> tuple[int, int]:
    batch_first = any(a.name == "layout" and a.i == 1 for a in node.attribute)
    return (shape[1], shape[0]) if batch_first else (shape[0], shape[1])


@dataclass(frozen=True)
class GraphCosts:
    multiply_adds: int  # per call
    weight_reads: dict[str, int]  # stored weight elements per dtype one call reads


def graph_costs(path) -> GraphCosts:
    """A graph's multiply-adds per call, and the stored weight elements per dtype one call reads: every
    weight-bearing node its own weights (two nodes sharing one read it twice), a recurrent node its
    recurrent weights once per step. One onnxruntime call gives every shape both need."""
    counts = _GraphCounts(path)
    counted = []  # (activation input whose shape gives the rows, stored input weight, recurrent weight or None, node)
    for node, w, r in counts.recurrent_nodes():
        counted.append((node.input[0], w, r, node))
    for node in counts.model.graph.node:
        weight = counts.stored(node.input[1]) if node.op_type in PRODUCTS and len(node.input) > 1 else None
        if weight is not None:
            counted.append((node.input[0], weight, None, None))
    shapes = counts.shapes(name for name, _, _, _ in counted)
    total, reads = 0, {}
    for name, (w_elements, w_dtype), recurrent, node in counted:
        reads[w_dtype] = reads.get(w_dtype, 0) + w_elements
        if recurrent is None:
            total += int(np.prod(shapes[name][:-1])) * w_elements
            continue
        r_elements, r_dtype = recurrent
        steps, batch = _steps_and_batch(node, shapes[name])
        total += steps * batch * (w_elements + r_elements)
        reads[r_dtype] = reads.get(r_dtype, 0) + steps * r_elements
    return GraphCosts(total, reads)


def artifact_costs(path) -> GraphCosts | None:
    """graph_costs of an .onnx artifact; None for an .ort file (the ORT format is not read here)."""
    return graph_costs(path) if Path(path).suffix.lower() == ".onnx" else None
