"""What an exported artifact holds: model card, inputs, outputs, states, op histogram, op precisions, size, hash."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from reference_runtime.constants import IMU_DIM
from reference_runtime.errors import InputError
from reference_runtime.artifacts.precision import check_card, measure_artifact
from reference_runtime.artifacts.card import parse_model_card
from reference_runtime.backends.onnxruntime import RESULT_NAMES

from mobileposer_export.export.manifest import artifact_digest

_ONNX_DTYPES = {1: "fp32", 10: "fp16", 11: "fp64", 3: "int8", 2: "uint8", 6: "int32", 7: "int64", 9: "bool", 16: "bf16",
                12: "uint32", 13: "uint64", 5: "int16", 4: "uint16", 22: "int4", 21: "uint4"}


def _precision_bucket(dtype: str) -> str:
    return dtype


def _inspect_onnx(path: Path) -> dict:
    import onnx

    try:
        model = onnx.load(str(path))
    except Exception as exc:  # onnx raises DecodeError and friends
        raise InputError(path, None, f"not a readable ONNX model (truncated or corrupt?): {exc}") from None
    inferred = onnx.shape_inference.infer_shapes(model)
    types = {}
    for value in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
        types[value.name] = _ONNX_DTYPES.get(value.type.tensor_type.elem_type, "other")
    for init in inferred.graph.initializer:
        types[init.name] = _ONNX_DTYPES.get(init.data_type, "other")

    def describe(value):
        dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in value.type.tensor_type.shape.dim]
        return {"name": value.name, "shape": dims, "dtype": _ONNX_DTYPES.get(value.type.tensor_type.elem_type, "other")}

    ops = Counter(node.op_type for node in model.graph.node)
    precision = Counter(_precision_bucket(types.get(node.output[0], "other")) for node in model.graph.node if node.output)
    weights = Counter(_precision_bucket(_ONNX_DTYPES.get(i.data_type, "other")) for i in model.graph.initializer)
    card_raw = {p.key: p.value for p in model.metadata_props}.get("model_card")
    return {"format": "onnx", "opset": max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=None),
            "inputs": [describe(v) for v in model.graph.input], "outputs": [describe(v) for v in model.graph.output],
            "ops": dict(ops.most_common()), "op_precision": dict(precision), "weight_precision": dict(weights),
            "card_raw": card_raw}


def _inspect_ort(path: Path) -> dict:
    from reference_runtime.backends.onnxruntime import OnnxRuntimeBackend

    session = OnnxRuntimeBackend._open_session(path, 1)
    ops: Counter = Counter()
    try:  # the ORT flatbuffer schema ships with onnxruntime's tools
        from onnxruntime.tools.ort_format_model.ort_flatbuffers_py import fbs

        root = fbs.InferenceSession.InferenceSession.GetRootAsInferenceSession(path.read_bytes(), 0)
        graph = root.Model().Graph()
        for i in range(graph.NodesLength()):
            ops[graph.Nodes(i).OpType().decode()] += 1
    except ImportError:
        pass
    dtype = {"tensor(float)": "fp32", "tensor(float16)": "fp16", "tensor(int8)": "int8"}
    describe = lambda v: {"name": v.name, "shape": list(v.shape), "dtype": dtype.get(v.type, v.type)}  # noqa: E731
    return {"format": "ort", "inputs": [describe(v) for v in session.get_inputs()],
            "outputs": [describe(v) for v in session.get_outputs()], "ops": dict(ops.most_common()),
            "op_precision": {}, "weight_precision": {},
            "card_raw": session.get_modelmeta().custom_metadata_map.get("model_card")}


def _inspect_coreml(path: Path) -> dict:
    from reference_runtime.backends.coreml_mil import load_model_proto, user_metadata
    from reference_runtime.backends.coreml_proto import DATA_TYPES

    model = load_model_proto(path)
    names = {v: k.lower().replace("float", "fp") for k, v in DATA_TYPES.items()}
    function = model.mlProgram.functions["main"]
    block = function.block_specializations[function.opset]

    def tensor_info(name, tensor):
        return {"name": name, "shape": [int(d.constant.size) for d in tensor.dimensions],
                "dtype": names.get(tensor.dataType, "other")}

    inputs, states = [], []
    for value in function.inputs:
        if value.type.HasField("stateType"):
            states.append(tensor_info(value.name, value.type.stateType.wrappedType.tensorType))
        else:
            inputs.append(tensor_info(value.name, value.type.tensorType))
    out_types = {}
    for op in block.operations:
        for o in op.outputs:
            if o.type.HasField("tensorType"):
                out_types[o.name] = o.type.tensorType
    outputs = [tensor_info(name, out_types[name]) for name in block.outputs if name in out_types]
    ops = Counter(op.type for op in block.operations)
    precision = Counter(_precision_bucket(names.get(op.outputs[0].type.tensorType.dataType, "other"))
                        for op in block.operations if op.type != "const" and op.outputs
                        and op.outputs[0].type.HasField("tensorType"))
    weights = Counter(_precision_bucket(names.get(op.outputs[0].type.tensorType.dataType, "other"))
                      for op in block.operations if op.type == "const" and op.outputs[0].type.tensorType.rank > 0)
    meta = model.description.metadata
    return {"format": "coreml", "specification_version": model.specificationVersion, "opset": function.opset,
            "author": meta.author, "version": meta.versionString, "short_description": meta.shortDescription,
            "inputs": inputs, "outputs": outputs, "mlstates": states, "ops": dict(ops.most_common()),
            "op_precision": dict(precision), "weight_precision": dict(weights),
            "card_raw": user_metadata(model).get("model_card")}


def inspect_artifact(path) -> dict:
    path = Path(path)
    if not path.exists():
        raise InputError(path, None, "artifact not found")
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        info = _inspect_onnx(path)
    elif suffix == ".ort":
        info = _inspect_ort(path)
    elif suffix == ".mlpackage":
        info = _inspect_coreml(path)
    else:
        raise InputError(path, None, "unknown artifact type; expected a .onnx, .ort or .mlpackage")
    raw = info.pop("card_raw")
    if raw is None:
        raise InputError(path, "model_card", "missing; not an mpx export")
    parsed = parse_model_card(raw, path)
    card = parsed.raw
    _check_step_graph(path, info, parsed)
    # the precision shown is the graph's own; a card claiming another is refused
    if suffix == ".mlpackage":
        from reference_runtime.backends.coreml_mil import check_card_precision, measure_precision

        measured = measure_precision(path)
        check_card_precision(path, card, measured)
        info["node_precision"] = measured.weights
    else:
        from reference_runtime.backends.onnxruntime import saturation_warning

        measured = measure_artifact(path)
        check_card(path, card, measured)
        info["node_precision"] = measured.nodes
        info["warnings"] = [w for w in (saturation_warning(path, measured),) if w]
    info["precision"] = measured.precision
    sha, size = artifact_digest(path)
    states = [{k: s[k] for k in ("name", "input", "output", "shape", "dtype")} for s in card.get("states", [])]
    return {"path": str(path), "sha256": sha, "bytes": size, **info, "states": states, "model_card": card}


def _check_step_graph(path: Path, info: dict, card) -> None:
    """The graph's inputs and outputs must be the step graph its card describes (states are inputs
    and outputs, except in MLState packages, which hold them inside)."""
    inputs = {v["name"]: list(v["shape"]) for v in info["inputs"]}
    outputs = {v["name"] for v in info["outputs"]}
    expected = {"imu": [1, IMU_DIM]}
    if not info.get("mlstates"):
        expected.update({s.input: list(s.shape) for s in card.states})
    for name, shape in expected.items():
        if inputs.get(name) != shape:
            got = "missing" if name not in inputs else f"shape {inputs[name]}"
            raise InputError(path, f"graph input {name}", f"expected {shape}, got {got}: not the step graph its card describes")
    extra = sorted(set(inputs) - set(expected))
    if extra:
        raise InputError(path, "graph inputs", f"unexpected inputs {extra}: not the step graph its card describes")
    wanted = set(RESULT_NAMES) | (set() if info.get("mlstates") else {s.output for s in card.states})
    missing = sorted(wanted - outputs)
    if missing:
        raise InputError(path, "graph outputs", f"missing {missing}: not the step graph its card describes")
