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
from dataclasses import dataclass
from pathlib import Path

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


@dataclass(frozen=True)
class MeasuredPrecision:
    precision: str              # fp32 / fp16 / int8 / int8-static / mixed / none
    nodes: dict[str, str]       # weight-bearing node, named as in the fp32 export -> its precision
    recurrent: frozenset[str]   # which of those nodes are recurrent (LSTM)
    weights: dict[str, int]     # stored weight elements per dtype
    # stored int8 (signed) weight elements of dynamic-int8 kernels: their products saturate on x86
    # without VNNI (machine.saturates_u8s8_products); the exporter stores uint8 + 128 instead
    signed_dynamic_weights: int = 0

    def expected(self, node: str, claim: str) -> str:
        """What `node` would measure in a graph of precision `claim` (fp32 / fp16 / int8 / int8-static)."""
        if claim in ("int8", "int8-static"):
            return claim if node in self.recurrent else "fp32"
        return claim


# ----- .onnx: protobuf wire format (artifacts.protobuf) -----

def _text(value) -> str:
    return bytes(value).decode("utf-8")


class ExternalData(Exception):
    """A tensor whose values live in another file (TensorProto data_location EXTERNAL)."""


def _tensor_type(buf) -> tuple[str, str, tuple[int, ...]]:
    """TensorProto: name (8), data_type (2), dims (1, packed or not); data_location (14) EXTERNAL (1)
    raises ExternalData: such values are in a file no manifest entry hashes."""
    name, dtype, dims, external = "", 0, [], False
    for field, value in _fields(buf):
        if field == 14 and value == 1:
            external = True
        elif field == 8:
            name = _text(value)
        elif field == 2:
            dtype = value
        elif field == 1:
            if isinstance(value, int):
                dims.append(value)
            else:
                pos = 0
                while pos < len(value):
                    dim, pos = _varint(value, pos)
                    dims.append(dim)
    if external:
        raise ExternalData(name)
    return name, DTYPES.get(dtype, f"type{dtype}"), tuple(dims)


def _onnx_graph(buf, nodes: list, tensors: dict) -> None:
    """GraphProto: node (1), initializer (5); subgraphs of node attributes are followed too."""
    for field, value in _fields(buf):
        if field == 5:
            name, dtype, dims = _tensor_type(value)
            tensors[name] = (dtype, dims)
        elif field == 1:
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
                            _onnx_graph(av, nodes, tensors)
                    if attr_name == "value" and tensor is not None:
                        constant = tensor
            nodes.append(Node(name, op_type, tuple(inputs), tuple(outputs)))
            if op_type == "Constant" and constant is not None and outputs:
                tensors[outputs[0]] = constant[1:]


def read_onnx_graph(path) -> Graph:
    path = Path(path)
    return parse_onnx(read_bytes(path, "the model"), path)


def parse_onnx(data: bytes, source=None) -> Graph:
    """The graph of a serialized ModelProto (graph is its field 7)."""
    nodes: list[Node] = []
    tensors: dict = {}
    try:
        graphs = [value for field, value in _fields(memoryview(data)) if field == 7]
        if not graphs:
            raise ValueError("no graph")
        for graph in graphs:
            _onnx_graph(graph, nodes, tensors)
    except (ValueError, IndexError, UnicodeDecodeError) as exc:
        raise InputError(source, None, f"not a readable ONNX model (truncated or corrupt?): {exc}") from None
    except ExternalData as exc:
        raise InputError(source, f"tensor {exc}", "stored in an external data file, which no manifest hash "
                                                   "covers; step graphs are self-contained (as mpx export writes them)") from None
    return Graph(tuple(nodes), tensors)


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
        tensors = {}
        for i in range(graph.InitializersLength()):
            t = graph.Initializers(i)
            tensors[t.Name().decode()] = (DTYPES.get(t.DataType(), f"type{t.DataType()}"),
                                          tuple(t.Dims(j) for j in range(t.DimsLength())))
        nodes = []
        for i in range(graph.NodesLength()):
            n = graph.Nodes(i)
            nodes.append(Node(n.Name().decode(), n.OpType().decode(),
                              tuple(n.Inputs(j).decode() for j in range(n.InputsLength())),
                              tuple(n.Outputs(j).decode() for j in range(n.OutputsLength()))))
    except OSError as exc:
        raise InputError(path, None, f"cannot read the model ({exc.strerror})") from None
    except Exception as exc:  # flatbuffers raises plain struct/index errors on a corrupt buffer
        raise InputError(path, None, f"not a readable ORT format model (truncated or corrupt?): {exc}") from None
    return Graph(tuple(nodes), tensors)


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
    return MeasuredPrecision(_overall(nodes, recurrent), nodes, frozenset(recurrent), weights, signed_dynamic)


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


def check_card(source, card: dict, measured: MeasuredPrecision) -> None:
    """A model card's precision, its plan and its per-node record must agree with the measurement."""
    check_claim(source, "model_card.precision", card.get("precision"), measured, plan_nodes(card))
    scheme = card.get("int8_scheme")
    stored = scheme.get("weights") if isinstance(scheme, dict) else None
    # older int8 cards say "int8 symmetric, per output channel": those graphs hold signed weights
    if isinstance(stored, str) and "uint8" in stored and measured.signed_dynamic_weights:
        raise InputError(source, "model_card.int8_scheme.weights",
                         f"says {stored!r}, but the graph's int8 kernels hold {measured.signed_dynamic_weights} signed int8 weights")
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
