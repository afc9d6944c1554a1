"""ONNX precisions through the libraries that implement them.

- fp16: onnxruntime.transformers.float16 (its copy of onnxconverter-common's converter handles the
  typed state outputs of these graphs; onnxconverter-common's own inserts mistyped casts here),
  graph inputs/outputs kept fp32, optional node block list.
- int8 dynamic: onnxruntime.quantization.quantize_dynamic: LSTM -> DynamicQuantizeLSTM with weights
  int8 per output channel, stored as uint8 + 128 so that no CPU's kernel saturates
  (store_weights_as_uint8); the input/output projections stay fp32 (see quantize_int8_dynamic).
- int8 static QDQ: quantize_static of the LSTMs (weights per tensor), calibrated by a CalibrationDataReader
  that streams sequences through the fp32 step graph carrying its state; in the incremental graph the
  LSTM cell states stay fp32 (quantize_int8_static says why).
- mixed: a per-node plan (QuantizationPlan: by node name, op type, default): fp32 / fp16 / int8 per node.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx

from reference_runtime.artifacts.config import Precision, QuantizationPlan
from reference_runtime.artifacts.manifest import CARD_KEY
from reference_runtime.constants import INCREMENTAL
from reference_runtime.errors import InputError
from reference_runtime.artifacts.precision import INTEGER_WEIGHT_SLOTS, measure_graph, parse_onnx
from reference_runtime.artifacts.card import parse_model_card

QUANTIZABLE_OPS = ("LSTM", "MatMul", "Gemm")
WEIGHT_SLOTS = {"LSTM": (1, 2)}  # the inputs a quantizer rewrites (LSTM: W and R; MatMul / Gemm: B)


def quantizable_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the weight-bearing nodes (LSTM, and MatMul/Gemm with a constant weight): the plan's units."""
    initializers = {i.name for i in model.graph.initializer}
    return [n.name for n in model.graph.node
            if n.op_type == "LSTM" or (n.op_type in ("MatMul", "Gemm") and len(n.input) > 1 and n.input[1] in initializers)]


def weight_groups(model: onnx.ModelProto) -> list[tuple[str, ...]]:
    """The quantizable nodes in groups that share one weight (the incremental graph runs each forward
    LSTM twice, on the same weights), in graph order; every node of a window graph is its own group.
    A group is quantized alike: int8 of one node's weight would turn its sharer's weight int8 too."""
    initializers = {i.name for i in model.graph.initializer}
    by_weight: dict[str, list[str]] = {}
    nodes = {n.name: n for n in model.graph.node}
    for name in quantizable_nodes(model):
        weight = nodes[name].input[1]
        by_weight.setdefault(weight if weight in initializers else name, []).append(name)
    return [tuple(group) for group in by_weight.values()]


def _card(model: onnx.ModelProto, source) -> dict:
    text = next((prop.value for prop in model.metadata_props if prop.key == CARD_KEY), None)
    return parse_model_card(text, source).raw


def _set_card(model: onnx.ModelProto, card: dict) -> None:
    for prop in model.metadata_props:
        if prop.key == CARD_KEY:
            prop.value = json.dumps(card)
            return
    model.metadata_props.add(key=CARD_KEY, value=json.dumps(card))


def _finish(model: onnx.ModelProto, card: dict, precision: str, plan: dict | None, dst: Path,
            node_precision: dict | None = None) -> Path:
    from onnxruntime.transformers.onnx_model import OnnxModel

    OnnxModel(model).topological_sort()  # the fp16 converter appends its Cast nodes at the end
    card = dict(card, precision=precision)
    if plan is not None:
        card["precision_plan"] = plan
    if node_precision is not None:
        card["node_precision"] = node_precision
    _set_card(model, card)
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))
    return dst


def pose_decode_nodes(model: onnx.ModelProto) -> list[str]:
    """The nodes between the pose head's last weight-bearing node and the `pose` output: the 6D ->
    matrix decode (normalisations, cross product) and the parent^T @ child products. In fp16 their
    matrices are off orthonormal by ~1e-3, so the fp16 conversion keeps them fp32."""
    producer = {out: node for node in model.graph.node for out in node.output}
    consumers: dict[str, list] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)

    def walk(tensors, upward: bool) -> set[str]:
        seen, stack = set(), list(tensors)
        while stack:
            tensor = stack.pop()
            for node in ([producer[tensor]] if tensor in producer else []) if upward else consumers.get(tensor, ()):
                if node.name not in seen:
                    seen.add(node.name)
                    stack.extend(node.input if upward else node.output)
        return seen

    weighted = [n for n in model.graph.node if n.name in set(quantizable_nodes(model))]
    after_weights = walk([t for n in weighted for t in n.output], upward=False)
    before_weights = walk([t for n in weighted for t in n.input], upward=True)
    decode = (walk(["pose"], upward=True) & after_weights) - before_weights - {n.name for n in weighted}
    return [n.name for n in model.graph.node if n.name in decode]


def convert_fp16(src, dst, keep_fp32_nodes=()) -> Path:
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = onnx.load(str(src))
    card = _card(model, src)
    block = list(keep_fp32_nodes) + pose_decode_nodes(model)
    converted = convert_float_to_float16(model, keep_io_types=True, node_block_list=block)
    _pass_fp32_between_blocked(converted, set(block))
    return _finish(converted, card, "fp16", None, Path(dst))


def _cast_to(node) -> int | None:
    return next((a.i for a in node.attribute if a.name == "to"), None)


def _pass_fp32_between_blocked(model: onnx.ModelProto, blocked: set[str]) -> None:
    """The converter passes every tensor from one blocked (fp32) node to the next through a Cast to
    fp16 and a Cast back, rounding it anyway: give the consumer the fp32 tensor itself."""
    float32, float16 = onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16
    graph = model.graph
    producer = {out: node for node in graph.node for out in node.output}
    fp32 = {o for node in graph.node if node.name in blocked for o in node.output}
    fp32 |= {i.name for i in graph.input if i.type.tensor_type.elem_type == float32}
    outputs = {o.name for o in graph.output}
    for node in list(graph.node):
        first = producer.get(node.input[0]) if node.op_type == "Cast" and _cast_to(node) == float32 else None
        if first is None or first.op_type != "Cast" or _cast_to(first) != float16 or first.input[0] not in fp32:
            continue
        if node.output[0] in outputs:  # a graph output keeps its name: an Identity of the fp32 tensor
            node.op_type = "Identity"
            del node.attribute[:]
            node.input[0] = first.input[0]
            continue
        for consumer in graph.node:
            consumer.input[:] = [first.input[0] if i == node.output[0] else i for i in consumer.input]
        graph.node.remove(node)
    used = {i for node in graph.node for i in node.input} | outputs
    for node in list(graph.node):
        if node.op_type == "Cast" and node.output[0] not in used:
            graph.node.remove(node)


@contextlib.contextmanager
def _scratch_cwd():
    """onnxruntime's quantizers drop scratch files (augmented models, external data) in the cwd."""
    previous = os.getcwd()
    with tempfile.TemporaryDirectory() as scratch:
        os.chdir(scratch)
        try:
            yield
        finally:
            os.chdir(previous)


SHARED_COPY = "__shared"  # suffix of the per-node copies _unshared makes (numbered after it)


def _unshared(model: onnx.ModelProto) -> dict[str, str]:
    """Give each weight-bearing node its own copy of a weight it shares (copy name -> original name).

    onnxruntime's LSTM quantizer reshapes the weight initializer in place, so the second LSTM on the
    same weight no longer sees a 3-D weight and falls back to a DequantizeLinear (an int8-static node
    in an int8 graph); _reshared merges the quantized copies again."""
    copies: dict[str, str] = {}
    initializers = {i.name: i for i in model.graph.initializer}
    nodes = {n.name: n for n in model.graph.node}
    for group in weight_groups(model):
        for k, name in enumerate(group[1:], 1):
            node = nodes[name]
            for slot in WEIGHT_SLOTS.get(node.op_type, (1,)):
                original = node.input[slot]
                if original not in initializers:
                    continue
                copy = onnx.TensorProto()
                copy.CopyFrom(initializers[original])
                copy.name = f"{original}{SHARED_COPY}{k}"
                model.graph.initializer.append(copy)
                node.input[slot] = copy.name
                copies[copy.name] = original
    return copies


def _same_tensor(a: onnx.TensorProto, b: onnx.TensorProto) -> bool:
    from onnx import numpy_helper
    return (a.data_type == b.data_type and list(a.dims) == list(b.dims)
            and np.array_equal(numpy_helper.to_array(a), numpy_helper.to_array(b)))


def _reshared(model: onnx.ModelProto, copies: dict[str, str]) -> None:
    """Point the nodes back at one initializer where a copy and its original quantized to the same
    bytes (and at the original where a copy stayed as it was), and drop the copies."""
    initializers = {i.name: i for i in model.graph.initializer}
    alias = {}
    for copy, original in copies.items():
        for name in list(initializers):
            if name.startswith(copy):
                twin = original + name[len(copy):]  # the quantizers name what they make after the weight
                if twin in initializers and _same_tensor(initializers[name], initializers[twin]):
                    alias[name] = twin
    for node in model.graph.node:
        node.input[:] = [alias.get(i, i) for i in node.input]
    kept = [i for i in model.graph.initializer if i.name not in alias]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)


def _quantized(src, quantize):
    """The model quantize(src path, out path) writes, run in a scratch cwd with `src` resolved first
    (weights shared between nodes given a copy each for the quantizer, merged again after)."""
    src = Path(src).resolve()  # before the cwd changes
    with tempfile.TemporaryDirectory() as tmp:
        model = onnx.load(str(src))
        copies = _unshared(model)
        if copies:
            src = Path(tmp) / "unshared.onnx"
            onnx.save(model, str(src))
        out = Path(tmp) / "q.onnx"
        with _scratch_cwd():
            quantize(str(src), str(out))
        quantized = onnx.load(str(out))
        _reshared(quantized, copies)
        return quantized


def _quiet_quantizer():
    logging.getLogger().setLevel(logging.ERROR)  # quantize_* log a pre-processing hint at WARNING on root
    warnings.filterwarnings("ignore", module="onnxruntime.quantization")


INT8_OPS = ("LSTM",)  # what the int8 and int8-static precisions quantize; plans may name any node


def measured_int8_scheme(model: onnx.ModelProto) -> dict:
    """The card's int8_scheme, read off the quantized graph: what it holds, not what was asked for."""
    return measure_graph(parse_onnx(model.SerializeToString())).int8_scheme


def store_weights_as_uint8(model: onnx.ModelProto) -> None:
    """Every int8 weight of an integer kernel becomes uint8 + 128 with its zero point + 128: the same
    integer sums, by kernels that cannot saturate. onnxruntime's x86 kernels for uint8 x int8 without
    VNNI (AVX2: Zen 1-3, Intel before Ice Lake) multiply with VPMADDUBSW, which clips each pair of
    products at int16, so int8 weights computed another function there: the demo's stream int8 on a
    Zen 3 drifted 4.56 cm per 10 s (0.146 mean logit error), against the 0.47 cm measured when its
    budget was set, and failed it. uint8 x uint8 widens to 16 bits first: with uint8 weights the same
    Zen 3 measures 0.47 cm (0.011). Weights shared by several nodes are converted once."""
    from onnx import numpy_helper

    initializers = {i.name: i for i in model.graph.initializer}
    converted = set()
    for node in model.graph.node:
        for weight_slot, zero_slot in INTEGER_WEIGHT_SLOTS.get(node.op_type, ()):
            if len(node.input) <= zero_slot or not node.input[zero_slot]:
                raise ValueError(f"{node.name}: an integer weight without a zero point; uint8 weights need one")
            for name in (node.input[weight_slot], node.input[zero_slot]):
                tensor = initializers[name]
                if name in converted or tensor.data_type != onnx.TensorProto.INT8:
                    continue
                values = numpy_helper.to_array(tensor).astype(np.int16) + 128
                tensor.CopyFrom(numpy_helper.from_array(values.astype(np.uint8), name))
                converted.add(name)


def quantize_int8_dynamic(src, dst, nodes=None) -> Path:
    """The `int8` precision: every LSTM's weights int8 (DynamicQuantizeLSTM), activations quantized on
    the fly. `nodes` instead names exactly which weight-bearing nodes to quantize (precision plans).

    The linear1/linear2 projections (3% of the weights) stay fp32: dynamic quantization gives their
    input one uint8 range over the whole 45-frame window of mixed IMU / joint features. Measured on the
    demo checkpoint's golden sequences: the whole graph in int8 drifts 3.8-4.0 cm per 10 s, the LSTMs
    alone 0.5 cm. Per-channel weights (also in plans) halve the joint-angle drift of per-tensor ones.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    _quiet_quantizer()
    source = onnx.load(str(src), load_external_data=False)
    card = _card(source, src)
    if nodes is not None:
        # quantize_dynamic first rewrites every Gemm as <name>_MatMul + <name>_Add, then matches
        # nodes_to_quantize against the new names: a Gemm is quantized under its MatMul's name
        gemms = {n.name for n in source.graph.node if n.op_type == "Gemm"}
        nodes = [f"{n}_MatMul" if n in gemms else n for n in nodes]
    model = _quantized(src, lambda src, out: quantize_dynamic(
        src, out, weight_type=QuantType.QInt8, per_channel=True,
        op_types_to_quantize=list(QUANTIZABLE_OPS if nodes is not None else INT8_OPS),
        nodes_to_quantize=list(nodes) if nodes is not None else None))
    store_weights_as_uint8(model)
    if nodes is None:
        card = dict(card, int8_scheme=measured_int8_scheme(model))
    return _finish(model, card, "int8", None, Path(dst))


class StepCalibrationReader:
    """Feeds quantize_static every input of every step (imu and states) of the fp32 graph over sequences."""

    def __init__(self, fp32_path, sequences, max_frames_per_sequence: int = 240):
        import onnxruntime as ort

        session = ort.InferenceSession(str(fp32_path), providers=["CPUExecutionProvider"])
        card = parse_model_card(session.get_modelmeta().custom_metadata_map.get(CARD_KEY), fp32_path)
        output_names = [o.name for o in session.get_outputs()]
        self._feeds: list[dict[str, np.ndarray]] = []
        for seq in sequences:
            states = {s.input: np.asarray(s.initial, dtype=np.float32).reshape(s.shape) for s in card.states}
            for frame in seq.imu[:max_frames_per_sequence]:
                feed = {"imu": frame.reshape(1, -1).astype(np.float32), **states}
                self._feeds.append(feed)
                produced = dict(zip(output_names, session.run(output_names, feed)))
                states = {s.input: produced[s.output] for s in card.states}
        self._iter = iter(self._feeds)

    def get_next(self):
        return next(self._iter, None)

    def rewind(self):
        self._iter = iter(self._feeds)


def _float_cell_states(model: onnx.ModelProto) -> None:
    """Take the Q/DQ pairs quantize_static put on every LSTM's cell state (input 6 initial_c, output 2
    Y_c) out again: their consumers read the float tensor."""
    graph = model.graph
    producer = {out: node for node in graph.node for out in node.output}
    cell = set()
    for lstm in (n for n in graph.node if n.op_type == "LSTM"):
        dq = producer.get(lstm.input[6]) if len(lstm.input) > 6 else None
        if dq is not None and dq.op_type == "DequantizeLinear":  # initial_c <- DQ <- Q <- the float tensor
            cell.add(producer[dq.input[0]].input[0])
        if len(lstm.output) > 2:
            cell.add(lstm.output[2])
    pairs = [q for q in graph.node if q.op_type == "QuantizeLinear" and q.input[0] in cell]
    quantized = {q.output[0]: q.input[0] for q in pairs}
    dequantize = [n for n in graph.node if n.op_type == "DequantizeLinear" and n.input[0] in quantized]
    float_of = {dq.output[0]: quantized[dq.input[0]] for dq in dequantize}
    for node in pairs + dequantize:
        graph.node.remove(node)
    for node in graph.node:
        node.input[:] = [float_of.get(i, i) for i in node.input]
    used = {i for node in graph.node for i in node.input}
    kept = [i for i in graph.initializer if i.name in used]  # drops the pairs' scales and zero points
    del graph.initializer[:]
    graph.initializer.extend(kept)


def quantize_int8_static(src, dst, sequences) -> Path:
    """QDQ int8 of the LSTMs (weights per tensor, int8 activations) calibrated on the step graph's real
    inputs. The projections stay fp32 for the reason quantize_int8_dynamic gives; measured on the demo
    checkpoint's golden sequences: 5.3 cm per 10 s of drift with them in int8, 2.2 cm without. ORT's CPU
    provider has no int8 LSTM kernel for QDQ, so this form is for accelerator back ends, not CPU speed.

    The incremental graph's LSTM cell states stay fp32 (_float_cell_states): it carries every forward
    LSTM's c from call to call, so an int8 c is rounded again each frame. c is long-tailed (joints
    layer 0: calibrated to +-37, an int8 step of 0.29, while its median |c| on the goldens is 0.14, half
    of its values round to 0): int8 c measured 2.78 deg mean, 16.5 deg p99, 37 cm per 10 s of drift on
    the goldens; calibrating on whole sequences instead of 240 frames, 3.2 deg and 43 cm (ranges are not
    what is short); fp32 c 0.20 deg, 0.64 deg, 2.4 cm. The window graphs run their bidirectional LSTMs
    from a zero state over each window (only the velocity LSTM carries its c); there fp32 c measured
    the same as int8 (stream: 0.199 deg either way, 2.3 against 2.2 cm), so they keep int8 c."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    _quiet_quantizer()
    card = _card(onnx.load(str(src), load_external_data=False), src)
    reader = StepCalibrationReader(src, sequences)
    model = _quantized(src, lambda src, out: quantize_static(
        # per tensor: onnxruntime's QDQ quantizer gives LSTM weights one scale per tensor even when asked
        # per channel (the same bytes either way), and the card states what the graph holds
        src, out, reader, quant_format=QuantFormat.QDQ, per_channel=False, activation_type=QuantType.QInt8,
        weight_type=QuantType.QInt8, op_types_to_quantize=list(INT8_OPS), calibrate_method=CalibrationMethod.MinMax,
        extra_options={"ActivationSymmetric": True}))
    if card.get("mode") == INCREMENTAL:
        _float_cell_states(model)
    return _finish(model, dict(card, int8_scheme=measured_int8_scheme(model)), "int8-static", None, Path(dst))


def apply_plan(src, dst, plan: QuantizationPlan | dict) -> Path:
    """Per-node precisions: int8 nodes by dynamic quantization, then fp16 nodes, the rest fp32."""
    plan = QuantizationPlan.of(plan)
    model = onnx.load(str(src))
    card = _card(model, src)
    known = set(quantizable_nodes(model))
    unknown = sorted(set(plan.nodes) - known)
    if unknown:
        raise InputError(plan.source, "nodes", f"not quantizable nodes of this graph: {', '.join(unknown[:5])}")
    op_types = {n.name: n.op_type for n in model.graph.node}
    nodes = plan.resolved((name, op_types[name]) for name in quantizable_nodes(model))
    for group in weight_groups(model):
        planned = [nodes.get(name, Precision.FP32) for name in group]
        if len(set(planned)) > 1:
            raise InputError(plan.source, f"nodes.{group[1]}",
                             f"shares its weights with {', '.join(n for n in group if n != group[1])}; plan them alike "
                             f"(planned {', '.join(f'{n} {p}' for n, p in zip(group, planned))})")
    int8 = [n for n, p in nodes.items() if p is Precision.INT8]
    fp16 = {n for n, p in nodes.items() if p is Precision.FP16}
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / "stage.onnx"
        if int8:
            quantize_int8_dynamic(src, stage, nodes=int8)
            staged = onnx.load(str(stage))
        else:
            staged = model
        if fp16:
            from onnxruntime.transformers.float16 import convert_float_to_float16
            # Block every node of the staged graph but the planned fp16 ones: the quantizer's own
            # nodes (DynamicQuantizeLinear, MatMulInteger, its int32 -> float Cast and scale Mul)
            # must stay fp32, or the Cast to fp16 overflows MatMulInteger's int32 accumulators.
            # quantize_dynamic rewrites every Gemm, quantized or not, as <name>_MatMul + <name>_Add
            planned = fp16 | {f"{n}_{part}" for n in fp16 for part in ("MatMul", "Add")}
            block = [n.name for n in staged.graph.node if n.name not in planned]
            staged = convert_float_to_float16(staged, keep_io_types=True, node_block_list=block)
            # e.g. the pose decode: fp32 from node to node, or its matrices are off orthonormal by ~3e-3
            _pass_fp32_between_blocked(staged, set(block))
    # the card records what the written graph measures; a plan entry the graph does not hold fails
    graph_measured = measure_graph(parse_onnx(staged.SerializeToString(), dst))
    measured = graph_measured.nodes
    if graph_measured.precision != "mixed":  # a card saying mixed over one precision throughout would lie
        raise InputError(plan.source, "nodes", f"gives every weight-bearing node {graph_measured.precision}: that is the "
                                               f"{graph_measured.precision} graph, not a mixed one")
    for name in sorted(set(nodes) | set(measured)):
        planned, got = nodes.get(name, "fp32"), measured.get(name, "removed")
        if got != planned:
            raise InputError(plan.source, f"nodes.{name}",
                             f"planned {planned}{'' if name in nodes else ' (unlisted)'}, but the quantized graph has "
                             f"that node {got}: this plan entry cannot be applied")
    # the card holds the plan node by node (its op-type and default rules resolved), as the runtime checks it
    recorded = QuantizationPlan(nodes, provenance=plan.provenance, results=plan.results)
    return _finish(staged, card, "mixed", recorded.to_json(), Path(dst), node_precision=measured)
