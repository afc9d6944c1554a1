"""An ONNX / ORT artifact's precision, measured from its graph, and the check of what a card claims.

The precision of a step graph is never taken from its model card or manifest: it is read off the
graph's op types and stored weight dtypes. A weight-bearing node (LSTM, MatMul/Gemm with a stored
weight, and the int8 forms onnxruntime's quantizer makes of them) measures
  int8          DynamicQuantizeLSTM, MatMulInteger and the fused dynamic-int8 matmuls (int8 weights,
                activations quantized at run time by DynamicQuantizeLinear),
  int8-static   a weight stored int8 and dequantized by a DequantizeLinear (QDQ), or a QLinear op,
  fp16 / fp32   the dtype its weights are stored in (a Cast in between does not change what is stored).
The artifact's precision follows from its nodes: fp32 or fp16 when every node is; int8 (int8-static)
when every recurrent node is int8 (int8-static) and the projections fp32, as the exporter's int8
precisions make them; mixed otherwise; none for a graph without weights.

.onnx files are read with a minimal protobuf wire-format reader (the few ModelProto fields needed),
so the runtime needs neither the `onnx` package nor torch; .ort files with the flatbuffer schema that
ships with onnxruntime.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.protobuf import _fields, _varint
from reference_runtime.errors import InputError
from reference_runtime.io.files import read_bytes

# TensorProto.DataType, which the ORT format's TensorDataType mirrors
DTYPES = {1: "fp32", 2: "uint8", 3: "int8", 4: "uint16", 5: "int16", 6: "int32", 7: "int64", 8: "string", 9: "bool",
          10: "fp16", 11: "fp64", 12: "uint32", 13: "uint64", 16: "bf16", 21: "uint4", 22: "int4"}
# which inputs of a weight-bearing op are its weights
WEIGHT_INPUTS = {"LSTM": (1, 2), "GRU": (1, 2), "RNN": (1, 2), "DynamicQuantizeLSTM": (1, 2), "MatMul": (1,),
                 "Gemm": (1,), "FusedMatMul": (1,), "FusedGemm": (1,), "Conv": (1,), "MatMulInteger": (1,),
                 "DynamicQuantizeMatMul": (1,), "MatMulIntegerToFloat": (1,), "ConvInteger": (1,),
                 "QLinearMatMul": (3,), "QLinearConv": (3,), "QGemm": (3,)}
INT8_DYNAMIC_OPS = {"DynamicQuantizeLSTM", "MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat", "ConvInteger"}
INT8_STATIC_OPS = {"QLinearMatMul", "QLinearConv", "QGemm"}
RECURRENT_OPS = {"LSTM", "GRU", "RNN", "DynamicQuantizeLSTM"}
# ops between a stored weight and the node using it that leave the stored values' precision as it is
PASS_THROUGH_OPS = {"Cast", "Transpose", "Identity", "DequantizeLinear", "Reshape", "Squeeze", "Unsqueeze"}
# what onnxruntime's quantizer (quantize_dynamic splits a Gemm into <name>_MatMul + <name>_Add and names
# a quantized node <name>_quant) and optimizer (fusions append /<Fusion>) make of a node's name
DERIVED_SUFFIXES = ("/MatMulAddFusion", "_quant", "Gemm_MatMul")


@dataclass(frozen=True)
class Node:
    name: str
    op_type: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]


@dataclass(frozen=True)
class Graph:
    nodes: tuple[Node, ...]
    tensors: dict[str, tuple[str, tuple[int, ...]]]  # stored tensors (initializers, Constant values): dtype, dims
    # the values of small stored 8-bit tensors: zero points, which say whether a scheme is symmetric
    small_8bit: dict[str, tuple[int, ...]] = field(default_factory=dict)
    source: str | None = None  # the file, for errors


@dataclass(frozen=True)
class MeasuredPrecision:
    precision: str              # fp32 / fp16 / int8 / int8-static / mixed / none
    nodes: dict[str, str]       # weight-bearing node, named as in the fp32 export -> its precision
    recurrent: frozenset[str]   # which of those nodes are recurrent (LSTM)
    weights: dict[str, int]     # stored weight elements per dtype
    # stored int8 (signed) weight elements of dynamic-int8 kernels: their products saturate on x86
    # without VNNI (machine.saturates_u8s8_products); the exporter stores uint8 + 128 instead
    signed_dynamic_weights: int = 0
    int8_scheme: dict | None = None  # what the integer nodes are (measure_int8_scheme); None without any

    def expected(self, node: str, claim: str) -> str:
        """What `node` would measure in a graph of precision `claim` (fp32 / fp16 / int8 / int8-static)."""
        if claim in ("int8", "int8-static"):
            return claim if node in self.recurrent else "fp32"
        return claim


# ----- .onnx: protobuf wire format (artifacts.protobuf) -----

def _text(value) -> str:
    return bytes(value).decode("utf-8")


class ControlFlow(Exception):
    """A node holding a subgraph (If, Loop, Scan): step graphs have none, and a branch's weights would be
    measured under names its sibling branch may reuse."""


class ExternalData(Exception):
    """A tensor whose values live in another file (TensorProto data_location EXTERNAL)."""


def _varints(value) -> list[int]:
    """A repeated varint field: one int, or a packed run of them."""
    if isinstance(value, int):
        return [value]
    out, pos = [], 0
    while pos < len(value):
        item, pos = _varint(value, pos)
        out.append(item)
    return out


SMALL_8BIT_ELEMENTS = 1 << 14  # zero points have one value per output channel at most


def _small_8bit(dtype: str, dims, raw, int32_data) -> tuple[int, ...] | None:
    """The values of an int8 / uint8 tensor of at most SMALL_8BIT_ELEMENTS, else None."""
    count = int(np.prod(dims)) if dims else 1
    if dtype not in ("int8", "uint8") or count > SMALL_8BIT_ELEMENTS:
        return None
    if raw is not None:
        values = tuple(np.frombuffer(bytes(raw), dtype=np.dtype(dtype)).tolist())
    else:  # int32_data holds each value as a varint (negative ones as 64-bit two's complement)
        values = tuple(v - (1 << 64) if v >= 1 << 63 else v for run in int32_data for v in _varints(run))
    return values if len(values) == count else None


def _tensor_type(buf) -> tuple[str, str, tuple[int, ...], tuple[int, ...] | None]:
    """TensorProto: name (8), data_type (2), dims (1, packed or not), and a small 8-bit tensor's values
    (raw_data 9 or int32_data 5); data_location (14) EXTERNAL (1) raises ExternalData: such values are
    in a file no manifest entry hashes."""
    name, dtype, dims, external, raw, int32_data = "", 0, [], False, None, []
    for number, value in _fields(buf):
        if number == 14 and value == 1:
            external = True
        elif number == 8:
            name = _text(value)
        elif number == 2:
            dtype = value
        elif number == 1:
            dims.extend(_varints(value))
        elif number == 9:
            raw = value
        elif number == 5:
            int32_data.append(value)  # decoded only for a small 8-bit tensor
    if external:
        raise ExternalData(name)
    dtype_name = DTYPES.get(dtype, f"type{dtype}")
    return name, dtype_name, tuple(dims), _small_8bit(dtype_name, dims, raw, int32_data)


def _onnx_graph(buf, nodes: list, tensors: dict, small: dict, initializers: list) -> None:
    """GraphProto: node (1), initializer (5); subgraphs of node attributes are followed too."""
    for number, value in _fields(buf):
        if number == 5:
            name, dtype, dims, values = _tensor_type(value)
            initializers.append(name)
            tensors[name] = (dtype, dims)
            if values is not None:
                small[name] = values
        elif number == 1:
            inputs, outputs, name, op_type, constant = [], [], "", "", None
            for f, v in _fields(value):
                if f == 1:
                    inputs.append(_text(v))
                elif f == 2:
                    outputs.append(_text(v))
                elif f == 3:
                    name = _text(v)
                elif f == 4:
                    op_type = _text(v)
                elif f == 5:  # AttributeProto: name (1), t (5), g (6), graphs (11)
                    attr_name, tensor = "", None
                    for af, av in _fields(v):
                        if af == 1:
                            attr_name = _text(av)
                        elif af == 5:
                            tensor = _tensor_type(av)
                        elif af in (6, 11):
                            raise ControlFlow(name or op_type)
                    if attr_name == "value" and tensor is not None:
                        constant = tensor
            nodes.append(Node(name, op_type, tuple(inputs), tuple(outputs)))
            if op_type == "Constant" and constant is not None and outputs:
                tensors[outputs[0]] = constant[1:3]
                if constant[3] is not None:
                    small[outputs[0]] = constant[3]


CONTROL_FLOW_REFUSED = "holds a subgraph (If, Loop, Scan); a step graph has no control flow, and a branch's nodes are not measured"


def _check_defined_once(nodes, initializers: list[str], source) -> None:
    """Every tensor has one definition (an initializer or one node's output): with two, which one runs
    is the runtime's choice and this reader's may differ (onnxruntime took an initializer's zero points,
    this reader a later Constant's)."""
    seen: set[str] = set()
    for name in [*initializers, *(out for node in nodes for out in node.outputs if out)]:
        if name in seen:
            raise InputError(source, f"tensor {name}", "is defined more than once (initializers and node outputs); "
                                                       "a graph's precision is measured from one definition per tensor")
        seen.add(name)


def read_onnx_graph(path) -> Graph:
    path = Path(path)
    return parse_onnx(read_bytes(path, "the model"), path)


def parse_onnx(data: bytes, source=None) -> Graph:
    """The graph of a serialized ModelProto (graph is its field 7)."""
    nodes: list[Node] = []
    tensors: dict = {}
    small: dict = {}
    initializers: list[str] = []
    try:
        graphs = [value for number, value in _fields(memoryview(data)) if number == 7]
        if not graphs:
            raise ValueError("no graph")
        for graph in graphs:
            _onnx_graph(graph, nodes, tensors, small, initializers)
    except (ValueError, IndexError, UnicodeDecodeError) as exc:
        raise InputError(source, None, f"not a readable ONNX model (truncated or corrupt?): {exc}") from None
    except ControlFlow as exc:
        raise InputError(source, f"node {exc}", CONTROL_FLOW_REFUSED) from None
    except ExternalData as exc:
        raise InputError(source, f"tensor {exc}", "stored in an external data file, which no manifest hash "
                                                   "covers; step graphs are self-contained (as mpx export writes them)") from None
    _check_defined_once(nodes, initializers, source)
    return Graph(tuple(nodes), tensors, small, None if source is None else str(source))


# ----- .ort: flatbuffers -----

def ort_schema():
    """onnxruntime's generated ORT-format flatbuffer module (fbs), loaded without onnxruntime.tools'
    package __init__, which imports torch when it is installed. Its modules import each other as
    `ort_flatbuffers_py.fbs.*`, so the package is registered under that name."""
    name = "ort_flatbuffers_py"
    if name not in sys.modules:
        import onnxruntime

        package_dir = Path(onnxruntime.__file__).parent / "tools" / "ort_format_model" / name
        spec = importlib.util.spec_from_file_location(name, package_dir / "__init__.py",
                                                      submodule_search_locations=[str(package_dir)])
        if spec is None or not (package_dir / "fbs").is_dir():
            raise ImportError(f"no ORT format schema in {package_dir}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return importlib.import_module(name + ".fbs")


def _ort_tensor(t, tensors: dict, small: dict, name: str | None = None) -> None:
    name = name if name is not None else t.Name().decode()
    dtype, dims = DTYPES.get(t.DataType(), f"type{t.DataType()}"), tuple(t.Dims(j) for j in range(t.DimsLength()))
    tensors[name] = (dtype, dims)
    values = _small_8bit(dtype, dims, t.RawDataAsNumpy() if t.RawDataLength() else None, ())
    if values is not None:
        small[name] = values


def _ort_graph(graph, nodes: list, tensors: dict, small: dict, initializers: list) -> None:
    """An ORT-format Graph: initializers, nodes and Constant values; a subgraph raises ControlFlow."""
    for i in range(graph.InitializersLength()):
        t = graph.Initializers(i)
        initializers.append(t.Name().decode())
        _ort_tensor(t, tensors, small)
    for i in range(graph.NodesLength()):
        n = graph.Nodes(i)
        node = Node(n.Name().decode(), n.OpType().decode(), tuple(n.Inputs(j).decode() for j in range(n.InputsLength())),
                    tuple(n.Outputs(j).decode() for j in range(n.OutputsLength())))
        nodes.append(node)
        for j in range(n.AttributesLength()):
            attribute = n.Attributes(j)
            if attribute.G() is not None or attribute.GraphsLength():
                raise ControlFlow(node.name or node.op_type)
            if node.op_type == "Constant" and attribute.T() is not None and node.outputs:
                _ort_tensor(attribute.T(), tensors, small, node.outputs[0])


def read_ort_graph(path) -> Graph:
    path = Path(path)
    try:
        fbs = ort_schema()
    except ImportError:
        raise InputError(path, None, "measuring an .ort model needs the ORT format schema that ships in "
                                     "onnxruntime/tools, which this onnxruntime lacks") from None
    try:
        data = path.read_bytes()
        if not fbs.InferenceSession.InferenceSession.InferenceSessionBufferHasIdentifier(data, 0):
            raise ValueError("no ORTM identifier")
        graph = fbs.InferenceSession.InferenceSession.GetRootAsInferenceSession(data, 0).Model().Graph()
        tensors, small, initializers, nodes = {}, {}, [], []
        _ort_graph(graph, nodes, tensors, small, initializers)
    except OSError as exc:
        raise InputError(path, None, f"cannot read the model ({exc.strerror})") from None
    except ControlFlow as exc:
        raise InputError(path, f"node {exc}", CONTROL_FLOW_REFUSED) from None
    except Exception as exc:  # flatbuffers raises plain struct/index errors on a corrupt buffer
        raise InputError(path, None, f"not a readable ORT format model (truncated or corrupt?): {exc}") from None
    _check_defined_once(nodes, initializers, path)
    return Graph(tuple(nodes), tensors, small, str(path))


# ----- measuring -----

def unit_name(name: str) -> str:
    """The name the fp32 export gave the node onnxruntime's tools derived `name` from."""
    changed = True
    while changed:
        changed = False
        for suffix in DERIVED_SUFFIXES:
            if name.endswith(suffix) and len(name) > len(suffix):
                name = name[:-len(suffix)] + ("Gemm" if suffix == "Gemm_MatMul" else "")
                changed = True
    return name


def _stored(graph: Graph, producers: dict, name: str):
    """(dtype, dims, dequantized) of the stored tensor behind `name`, or None for a computed value."""
    dequantized = False
    for _ in range(len(graph.nodes) + 1):
        if name in graph.tensors:
            dtype, dims = graph.tensors[name]
            return dtype, dims, dequantized
        node = producers.get(name)
        if node is None or node.op_type not in PASS_THROUGH_OPS or not node.inputs:
            return None
        dequantized |= node.op_type == "DequantizeLinear"
        name = node.inputs[0]
    return None


# ----- the int8 scheme: how the integer weights and activations are stored -----

# (integer weight, its zero point) input slots of the dynamic-int8 kernels and the QOperator ops
INTEGER_WEIGHT_SLOTS = {"DynamicQuantizeLSTM": ((1, 9), (2, 11)), "MatMulInteger": ((1, 3),),
                        "DynamicQuantizeMatMul": ((1, 3),), "MatMulIntegerToFloat": ((1, 5),), "ConvInteger": ((1, 3),),
                        "QLinearMatMul": ((3, 5),), "QLinearConv": ((3, 5),), "QGemm": ((3, 5),)}
QOPERATOR_ACTIVATION_ZERO_POINT = 2
FLOAT_OP = {"DynamicQuantizeLSTM": "LSTM", "MatMulInteger": "MatMul", "DynamicQuantizeMatMul": "MatMul",
            "MatMulIntegerToFloat": "MatMul", "ConvInteger": "Conv", "QLinearMatMul": "MatMul", "QLinearConv": "Conv",
            "QGemm": "Gemm"}
DYNAMIC_ACTIVATIONS = "uint8, range computed per tensor at run time"
FP32_CELL_STATES = "fp32 (every LSTM's initial_c and Y_c)"


def _dequantizer(producers: dict, name: str):
    """The DequantizeLinear node `name` comes from (through ops that keep values as they are), or None."""
    for _ in range(len(producers) + 1):
        node = producers.get(name)
        if node is None or node.op_type not in PASS_THROUGH_OPS or not node.inputs:
            return None
        if node.op_type == "DequantizeLinear":
            return node
        name = node.inputs[0]
    return None


def _zero_points(graph: Graph, name: str | None) -> tuple[int, ...] | None:
    """A zero point's values (an absent one is 0), None when they are not stored small."""
    if not name:
        return (0,)
    return graph.small_8bit.get(name)


def _symmetric(dtype: str, zero_points) -> bool:
    return zero_points is not None and set(zero_points) == {128 if dtype == "uint8" else 0}


def _weights_text(dtype: str, zero_points, leading: int) -> str:
    symmetric = _symmetric(dtype, zero_points)
    base = "int8 symmetric" if symmetric else f"{dtype} asymmetric"
    granularity = "per output channel" if zero_points is not None and len(zero_points) > leading else "per tensor"
    if symmetric and dtype == "uint8":
        return f"{base} {granularity}, stored as uint8 with zero point 128"
    return f"{base}, {granularity}"


def _activations_text(dtype: str, zero_points, scale_elements: int) -> str:
    """Stored activation ranges, by value: uint8 with zero point 128 is int8 symmetric (onnxruntime's
    optimizer turns int8 activations into that form when it writes an .ort file)."""
    kind = "int8 symmetric" if _symmetric(dtype, zero_points) else f"{dtype} asymmetric"
    return f"{kind}, calibrated min/max {'per tensor' if scale_elements == 1 else 'per channel'}"


def _elements(graph: Graph, name: str) -> int:
    dims = graph.tensors.get(name, ("", ()))[1]
    return int(np.prod(dims)) if dims else 1


def measure_int8_scheme(graph: Graph) -> dict | None:
    """What a model card's int8_scheme states, measured from the graph's integer nodes: the float ops
    they stand for, how their weights are stored (dtype, zero points: symmetric or not, one per output
    channel or per tensor), their activations (quantized at run time, or a stored range), and for QDQ
    LSTMs whether the cell states stay fp32. None for a graph without integer weights."""
    producers = {out: node for node in graph.nodes for out in node.outputs}
    quantized = {name for node in graph.nodes if node.op_type == "QuantizeLinear" for name in node.inputs[:1]}
    ops, formats, weights, activations, cells = set(), set(), set(), set(), []
    for node in graph.nodes:
        slots = INTEGER_WEIGHT_SLOTS.get(node.op_type)
        if slots is not None:
            stored = [(graph.tensors.get(node.inputs[w], ("", ()))[0], node.inputs[w],
                       node.inputs[z] if z < len(node.inputs) else None) for w, z in slots if w < len(node.inputs)]
            dims = graph.tensors.get(stored[0][1], ("", ()))[1]
            leading = dims[0] if node.op_type in RECURRENT_OPS and dims else 1  # an LSTM's weights: one per direction
            for dtype, _, zero in stored:
                weights.add(_weights_text(dtype, _zero_points(graph, zero), leading))
            ops.add(FLOAT_OP[node.op_type])
            if node.op_type in INT8_STATIC_OPS:
                formats.add("QOperator")
                zero = node.inputs[QOPERATOR_ACTIVATION_ZERO_POINT]
                dtype = graph.tensors.get(zero, ("uint8", ()))[0]
                activations.add(_activations_text(dtype, _zero_points(graph, zero), _elements(graph, node.inputs[1])))
            else:
                activations.add(DYNAMIC_ACTIVATIONS)
            continue
        indices = WEIGHT_INPUTS.get(node.op_type)
        if indices is None:
            continue
        dequantized = [_dequantizer(producers, node.inputs[i]) for i in indices if i < len(node.inputs) and node.inputs[i]]
        dequantized = [dq for dq in dequantized if dq is not None
                       and graph.tensors.get(dq.inputs[0], ("", ()))[0] in ("int8", "uint8")]
        if not dequantized:
            continue
        ops.add(node.op_type)
        formats.add("QDQ")
        for dq in dequantized:
            dtype, dims = graph.tensors[dq.inputs[0]]
            leading = dims[0] if node.op_type in RECURRENT_OPS and dims else 1
            zero = dq.inputs[2] if len(dq.inputs) > 2 else None
            weights.add(_weights_text(dtype, _zero_points(graph, zero), leading))
        x = _dequantizer(producers, node.inputs[0])
        if x is None:
            activations.add("fp32")
        else:
            zero = x.inputs[2] if len(x.inputs) > 2 else None
            dtype = graph.tensors.get(zero, ("unstored", ()))[0] if zero else "uint8"  # ONNX: no zero point is uint8 0
            activations.add(_activations_text(dtype, _zero_points(graph, zero), _elements(graph, x.inputs[1])))
        if node.op_type == "LSTM":
            initial_c = node.inputs[6] if len(node.inputs) > 6 else ""
            y_c = node.outputs[2] if len(node.outputs) > 2 else ""
            cells.append(not (initial_c and _dequantizer(producers, initial_c)) and not (y_c and y_c in quantized))
    if not ops:
        return None
    scheme = {"ops": sorted(ops)}
    if formats:
        scheme["format"] = "; ".join(sorted(formats))
    scheme["weights"] = "; ".join(sorted(weights))
    scheme["activations"] = "; ".join(sorted(activations))
    if cells and all(cells):
        scheme["cell_states"] = FP32_CELL_STATES
    return scheme


def measure_graph(graph: Graph) -> MeasuredPrecision:
    producers = {out: node for node in graph.nodes for out in node.outputs}
    nodes: dict[str, str] = {}
    recurrent = set()
    weights: dict[str, int] = {}
    signed_dynamic = 0
    for node in graph.nodes:
        indices = WEIGHT_INPUTS.get(node.op_type)
        if indices is None:
            continue
        stored = [_stored(graph, producers, node.inputs[i]) for i in indices if i < len(node.inputs) and node.inputs[i]]
        stored = [s for s in stored if s is not None and len(s[1]) >= 2]
        if not stored:
            continue  # a product of two computed values, not a weight
        if node.op_type in INT8_DYNAMIC_OPS:
            precision = "int8"
        elif node.op_type in INT8_STATIC_OPS or any(deq and dtype in ("int8", "uint8") for dtype, _, deq in stored):
            precision = "int8-static"
        else:
            precision = "+".join(sorted({dtype for dtype, _, _ in stored}))
        name = unit_name(node.name)
        if not name or name in nodes:  # nodes are measured, planned and recorded by name
            raise InputError(graph.source, f"node {name!r}" if name else f"a {node.op_type} node",
                             "weight-bearing nodes need distinct, non-empty names for their precision to be measured"
                             if name else "has no name; weight-bearing nodes are measured by name")
        nodes[name] = precision
        if node.op_type in RECURRENT_OPS:
            recurrent.add(name)
        for dtype, dims, _ in stored:
            count = 1
            for d in dims:
                count *= d
            weights[dtype] = weights.get(dtype, 0) + count
            if dtype == "int8" and node.op_type in INT8_DYNAMIC_OPS:
                signed_dynamic += count
    return MeasuredPrecision(_overall(nodes, recurrent), nodes, frozenset(recurrent), weights, signed_dynamic,
                             measure_int8_scheme(graph))


def _overall(nodes: dict[str, str], recurrent: set[str]) -> str:
    if not nodes:
        return "none"
    values = set(nodes.values())
    if len(values) == 1 and values <= {"fp32", "fp16"}:
        return values.pop()
    for claim in ("int8", "int8-static"):
        if recurrent and all(p == (claim if n in recurrent else "fp32") for n, p in nodes.items()):
            return claim
    return "mixed"


def measure_artifact(path) -> MeasuredPrecision:
    """The measured precision of an .onnx or .ort file."""
    path = Path(path)
    graph = read_ort_graph(path) if path.suffix.lower() == ".ort" else read_onnx_graph(path)
    return measure_graph(graph)


# ----- what a card or manifest claims -----

def plan_nodes(card: dict):
    plan = card.get("precision_plan")
    return plan.get("nodes") if isinstance(plan, dict) else None


def check_claim(source, field: str, claim, measured: MeasuredPrecision, plan_nodes=None) -> None:
    """`claim` (a card's or manifest's precision) must be what the graph measures; a `mixed` claim is
    checked node by node against its plan (nodes the plan leaves out are fp32)."""
    if claim == "mixed" and isinstance(plan_nodes, dict):
        for name in plan_nodes:
            if name not in measured.nodes:
                raise InputError(source, field, f"the plan names node {name}, which is not a weight-bearing node of the graph")
        for name, got in measured.nodes.items():
            planned = plan_nodes.get(name, "fp32")
            if planned != got:
                raise InputError(source, field, f"mixed, planning node {name} as {planned}, but that node measures {got} "
                                                 "in the graph")
        if measured.precision != "mixed":  # a plan of one precision throughout is that precision
            raise InputError(source, field, f"says 'mixed', but every node of the graph measures {measured.precision}")
        return
    if claim == measured.precision:
        return
    if claim in ("fp32", "fp16", "int8", "int8-static"):
        for name, got in measured.nodes.items():
            want = measured.expected(name, claim)
            if got != want:
                raise InputError(source, field, f"says {claim!r}, but node {name} measures {got}, not {want}; "
                                                 f"the graph measures {measured.precision}")
    raise InputError(source, field, f"says {claim!r}, but the graph measures {measured.precision!r}")


def check_int8_scheme(source, claimed, measured: dict | None) -> None:
    """A card's int8_scheme, where it has one, must be what measure_int8_scheme reads off the graph, key
    by key (older cards of signed-int8 exports say "int8 symmetric, per output channel": so do their graphs)."""
    if claimed is None:
        return
    if not isinstance(claimed, dict):
        raise InputError(source, "model_card.int8_scheme", f"expected an object, got {type(claimed).__name__}")
    if measured is None:
        raise InputError(source, "model_card.int8_scheme", "describes integer weights, but the graph holds none")
    for key in [*measured, *(k for k in claimed if k not in measured)]:
        if claimed.get(key) != measured.get(key):
            raise InputError(source, f"model_card.int8_scheme.{key}",
                             f"says {claimed.get(key)!r}, but the graph measures {measured.get(key)!r}")


def check_card(source, card: dict, measured: MeasuredPrecision) -> None:
    """A model card's precision, its plan and its per-node record must agree with the measurement."""
    check_claim(source, "model_card.precision", card.get("precision"), measured, plan_nodes(card))
    if card.get("int8_scheme") is None and card.get("precision") in ("int8", "int8-static") and measured.int8_scheme:
        raise InputError(source, "model_card.int8_scheme", f"missing: an {card['precision']} card states its scheme, and "
                                                          f"the graph's integer nodes measure {measured.int8_scheme}")
    check_int8_scheme(source, card.get("int8_scheme"), measured.int8_scheme)
    record = card.get("node_precision")
    if record is None:
        return
    if not isinstance(record, dict):
        raise InputError(source, "model_card.node_precision", "expected an object mapping node names to precisions")
    for name in sorted(set(record) | set(measured.nodes)):
        if record.get(name) != measured.nodes.get(name):
            raise InputError(source, "model_card.node_precision",
                             f"records node {name} as {record.get(name) or 'absent'}, but the graph measures "
                             f"{measured.nodes.get(name) or 'no such weight-bearing node'}")
