"""ONNX export of a step graph, and its ONNX Runtime Mobile (.ort) form."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from reference_runtime.artifacts.manifest import CARD_KEY
from reference_runtime.constants import IMU_DIM

from mobileposer_export.export.card import card_json
from mobileposer_export.export.step_graph import OnlineStep

OPSET = 18
REQUIRED_OPERATORS_SUFFIX = ".required_operators.config"


def export_onnx(step: OnlineStep, initial: dict, path: Path, card: dict) -> Path:
    """Trace `step` (a window StepGraph or the IncrementalStepGraph) to ONNX at `path` with static
    shapes, the card's input and output names, and the model card embedded."""
    path = Path(path)
    inputs, outputs = card["input_order"], card["output_order"]
    # a zero frame and the initial states, in the graph's input order
    example = (torch.zeros(1, IMU_DIM),) + tuple(torch.from_numpy(np.array(initial[name], dtype=np.float32))
                                                 for name in inputs[1:])
    with warnings.catch_warnings(), torch.no_grad():
        # the TorchScript exporter maps nn.LSTM onto ONNX LSTM nodes (the dynamo one is ~15x slower here);
        # its deprecation and batch-size warnings do not apply to these fixed-shape graphs
        warnings.simplefilter("ignore")
        torch.onnx.export(step.eval(), example, str(path), input_names=list(inputs),
                          output_names=list(outputs), opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)
    ahead = f", lookahead {card['lookahead']}" if "lookahead" in card else ""
    return finish_traced(path, card, f"MobilePoser {card['mode']} step graph ({card['precision']}{ahead}): "
                                     "one call per IMU frame")


def finish_traced(path: Path, card: dict, description: str) -> Path:
    """A traced step graph made whole: shapes inferred, the model card embedded, static shapes and
    the full ONNX checker required, saved in place."""
    model = onnx.load(str(path))
    _share_initializers(model)
    model = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)
    model.producer_name = "mobileposer-export"
    model.doc_string = description
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = CARD_KEY, card_json(card)
    check_static(model)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def _share_initializers(model: onnx.ModelProto) -> None:
    """Consumers of an Identity of a weight read the weight itself. The exporter routes a module's second
    use (the incremental graph runs each forward LSTM twice) through such Identities; the quantizers
    cannot see a weight behind one, and int8 kept an fp32 copy of each shared LSTM weight (the
    incremental int8 graph: 18.4 MB, 7.6 MB with the weights shared). The window graphs have none."""
    graph = model.graph
    initializers = {i.name for i in graph.initializer}
    outputs = {o.name for o in graph.output}
    aliases = {n.output[0]: n.input[0] for n in graph.node
               if n.op_type == "Identity" and n.input[0] in initializers and n.output[0] not in outputs}
    for node in graph.node:
        node.input[:] = [aliases.get(name, name) for name in node.input]
    kept = [n for n in graph.node if not (n.op_type == "Identity" and n.output[0] in aliases)]
    del graph.node[:]
    graph.node.extend(kept)


def check_static(model: onnx.ModelProto) -> None:
    """Every graph input and output has a fully known static shape."""
    for value in list(model.graph.input) + list(model.graph.output):
        tensor = value.type.tensor_type
        if not tensor.HasField("shape") or not all(d.HasField("dim_value") for d in tensor.shape.dim):
            raise ValueError(f"ONNX value {value.name} lacks a static shape")


@contextlib.contextmanager
def _quiet_logger(name: str):
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


# onnxruntime's converter reads its optimization level from this variable (default "all")
ORT_LEVEL_VARIABLE = "ORT_CONVERT_ONNX_MODELS_TO_ORT_OPTIMIZATION_LEVEL"


@contextlib.contextmanager
def _environment(name: str, value: str):
    previous = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = previous


def convert_to_ort(onnx_path: Path, ort_path: Path) -> tuple[Path, Path]:
    """Write the ORT Mobile form of `onnx_path` and, beside it, its required-operators config.

    The .ort holds the weights in the dtype the .onnx does: at level "all" the CPU provider, which has
    no fp16 LSTM/Gemm kernels, constant-folds the Casts it inserts in front of fp16 weights into fp32
    copies of them (an "fp16" .ort of 26.9 MB holding fp32 weights); level "extended" keeps the fp16
    weights and the Casts, and is used for graphs that store any fp16 weight. The price: a session on
    an .ort does not fold those Casts, so each call casts the weights (measured on a loaded 2-core
    machine: 40 ms a step against 28 ms for the fp32 .ort); the fp16 .ort is the download-size form.
    The written .ort must measure as the .onnx does, or the export fails. Its bytes are made
    canonical (_canonical_ort).
    """
    from onnxruntime.tools.convert_onnx_models_to_ort import OptimizationStyle, convert_onnx_models_to_ort

    from reference_runtime.artifacts.precision import measure_artifact

    ort_path = Path(ort_path)
    config_path = ort_path.with_name(ort_path.stem + REQUIRED_OPERATORS_SUFFIX)
    measured = measure_artifact(onnx_path)
    level = "extended" if measured.weights.get("fp16") else "all"
    with tempfile.TemporaryDirectory(dir=ort_path.parent, prefix=".ort-") as tmp:
        source = Path(tmp) / "model.onnx"
        shutil.copyfile(onnx_path, source)
        out_dir = Path(tmp) / "out"
        # the converter narrates on stdout; keep the CLI's own output clean
        with contextlib.redirect_stdout(io.StringIO()), _quiet_logger("ort_format_model.utils"), \
                _environment(ORT_LEVEL_VARIABLE, level):
            convert_onnx_models_to_ort(source, output_dir=out_dir, optimization_styles=[OptimizationStyle.Fixed])
        produced = list(out_dir.glob("*.ort"))
        configs = list(out_dir.glob("*.config"))
        if len(produced) != 1 or len(configs) != 1:
            raise RuntimeError(f"ORT conversion produced {produced} and {configs}; expected one model and one config")
        produced[0].write_bytes(_canonical_ort(produced[0].read_bytes()))
        got = measure_artifact(produced[0])
        if (got.precision, got.nodes, set(got.weights)) != (measured.precision, measured.nodes, set(measured.weights)):
            raise RuntimeError(f"the ORT form of {onnx_path.name} measures {got.precision} {got.weights}, "
                               f"the ONNX model {measured.precision} {measured.weights}")
        shutil.move(str(produced[0]), ort_path)
        # the generated header names the temporary model; name the real one instead
        lines = [f"# - {ort_path.name}" if line.startswith("# - ") else line
                 for line in configs[0].read_text().splitlines()]
        config_path.write_text("\n".join(lines) + "\n")
    return ort_path, config_path


def _table_vector(builder, start_vector, offsets) -> int:
    """A flatbuffer vector of the tables at `offsets`, in order (flatbuffers build back to front)."""
    start_vector(builder, len(offsets))
    for offset in reversed(offsets):
        builder.PrependUOffsetTRelative(offset)
    return builder.EndVector()


def _table(builder, table, **fields) -> int:
    """One flatbuffer table of the generated module `table`, its fields added in the order given (strings
    and vectors must be built before: a table cannot be nested in another's building)."""
    table.Start(builder)
    for name, value in fields.items():
        getattr(table, "Add" + name)(builder, value)
    return table.End(builder)


def _canonical_ort(data: bytes) -> bytes:
    """The same ORT model with its kernel type string resolver written in sorted order.

    onnxruntime serializes the resolver from a hash map whose seed is an address, so its layout (and
    the file's first few KB) changes from process to process while everything else is identical. A
    flatbuffer is written back to front, children before parents, and the resolver and the root table
    are written after the model, so they lie in front of it: this keeps the model's bytes (everything
    from the model table on) as they are and rebuilds the resolver, sorted by operator and type
    string, and the root table in front of them.
    """
    import flatbuffers

    from reference_runtime.artifacts.precision import ort_schema

    fbs = ort_schema()

    root = fbs.InferenceSession.InferenceSession.GetRootAsInferenceSession(data, 0)
    tab = root._tab
    if tab.Offset(8):  # a deprecated session state: not written by this onnxruntime; keep the file as is
        return data
    model_pos = tab.Indirect(tab.Pos + tab.Offset(6))
    model_vtable = model_pos - flatbuffers.encode.Get(flatbuffers.packer.soffset, data, model_pos)
    cut = min(model_pos, model_vtable)
    resolver = root.KernelTypeStrResolver()
    ops = []
    for i in range(resolver.OpKernelTypeStrArgsLength()):
        op = resolver.OpKernelTypeStrArgs(i)
        entries = []
        for j in range(op.KernelTypeStrArgsLength()):
            entry = op.KernelTypeStrArgs(j)
            args = [(entry.Args(k).ArgType(), entry.Args(k).Index()) for k in range(entry.ArgsLength())]
            entries.append((entry.KernelTypeStr(), args))
        ops.append((op.OpId(), sorted(entries)))
    ops.sort()

    builder = flatbuffers.Builder(len(data) - cut + 4096)
    tail = data[cut:]
    builder.head = len(builder.Bytes) - len(tail)
    builder.Bytes[builder.head:] = tail  # offsets count from the end, so the model's stay valid
    end = len(data)  # an object at position p of `data` is at offset end - p from the end
    op_offsets = []
    for op_id, entries in ops:
        entry_offsets = []
        for type_str, args in entries:
            arg_offsets = [_table(builder, fbs.ArgTypeAndIndex, ArgType=arg_type, Index=index)
                           for arg_type, index in args]
            args_vector = _table_vector(builder, fbs.KernelTypeStrArgsEntry.StartArgsVector, arg_offsets)
            entry_offsets.append(_table(builder, fbs.KernelTypeStrArgsEntry,
                                        KernelTypeStr=builder.CreateString(type_str), Args=args_vector))
        entries_vector = _table_vector(builder, fbs.OpIdKernelTypeStrArgsEntry.StartKernelTypeStrArgsVector,
                                       entry_offsets)
        op_offsets.append(_table(builder, fbs.OpIdKernelTypeStrArgsEntry, OpId=builder.CreateString(op_id),
                                 KernelTypeStrArgs=entries_vector))
    ops_vector = _table_vector(builder, fbs.KernelTypeStrResolver.StartOpKernelTypeStrArgsVector, op_offsets)
    resolver_offset = _table(builder, fbs.KernelTypeStrResolver, OpKernelTypeStrArgs=ops_vector)
    session = _table(builder, fbs.InferenceSession, OrtVersion=builder.CreateString(root.OrtVersion()),
                     Model=end - model_pos, KernelTypeStrResolver=resolver_offset)
    # flatbuffers align from the end: a total length that is a multiple of 16 keeps the model's alignment
    builder.minalign = max(builder.minalign, 16)
    builder.Finish(session, file_identifier=data[4:8])
    return bytes(builder.Output())
