"""Core ML (mlprogram) conversion of the step graphs: iOS17 with explicit states, iOS18 with MLState."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import uuid
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from reference_runtime.artifacts.card import parse_model_card
from reference_runtime.artifacts.manifest import CARD_KEY
from reference_runtime.constants import IMU_DIM

from mobileposer_export.export.card import card_json
from mobileposer_export.export.step_graph import (
    RESULT_OUTPUTS, StateSpec, StatefulStepGraph, stateful_states_entry, step_output_names,
)

TARGETS = ("ios17", "ios18")
FP16_OPS_OF_MIXED = frozenset({"lstm", "linear", "matmul", "relu"})
AUTHOR = "mobileposer-export"


@contextlib.contextmanager
def quiet_coremltools():
    """coremltools warns about the untested torch version and prints progress bars; neither helps a user here."""
    logger = logging.getLogger("coremltools")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _ct():
    with quiet_coremltools():
        import coremltools as ct
    _register_fixes()
    return ct


_FIXES_REGISTERED = False


def _register_fixes() -> None:
    """Converters coremltools 9 lacks or gets wrong for these graphs.

    - aten::Int after size(): coremltools calls int() on a one-element array, which numpy 2.4 refuses.
    - aten::linalg_cross: not implemented.
    """
    global _FIXES_REGISTERED
    if _FIXES_REGISTERED:
        return
    from coremltools.converters.mil import Builder as mb
    from coremltools.converters.mil.frontend.torch.ops import _get_inputs
    from coremltools.converters.mil.frontend.torch.torch_op_registry import register_torch_op

    @register_torch_op(torch_alias=["int"], override=True)
    def _int(context, node):
        x = _get_inputs(context, node, expected=1)[0]
        if x.can_be_folded_to_const():
            res = mb.const(val=np.int32(np.asarray(x.val).item()), name=node.name)
        else:
            source = mb.squeeze(x=x, name=node.name + "_item") if len(x.shape) > 0 else x
            res = mb.cast(x=source, dtype="int32", name=node.name)
        context.add(res, node.name)

    @register_torch_op(override=True)
    def linalg_cross(context, node):
        # not in coremltools 9; the cyclic form a[i+1] b[i+2] - a[i+2] b[i+1] along `dim`
        a, b, dim = _get_inputs(context, node, expected=3)
        axis = int(dim.val)
        def roll(x, order, tag):
            return mb.gather(x=x, indices=np.array(order, dtype=np.int32), axis=axis, name=f"{node.name}_{tag}")
        left = mb.mul(x=roll(a, [1, 2, 0], "a1"), y=roll(b, [2, 0, 1], "b2"), name=node.name + "_left")
        right = mb.mul(x=roll(a, [2, 0, 1], "a2"), y=roll(b, [1, 2, 0], "b1"), name=node.name + "_right")
        context.add(mb.sub(x=left, y=right, name=node.name), node.name)

    _FIXES_REGISTERED = True


def _without_empty_concat_parts(traced) -> None:
    """Drop, in place, the zero-size tensors a traced graph concatenates (the incremental graph at
    lookahead 0 appends the frame to frames[1:], which is empty). MIL has no empty tensors:
    coremltools converts such a slice to one element, and the concatenation comes out a frame longer."""
    graph = traced.graph
    torch._C._jit_pass_inline(graph)
    for node in graph.findAllNodes("aten::cat"):
        parts = node.inputsAt(0).node()
        if parts.kind() != "prim::ListConstruct":
            continue
        for i in reversed(range(parts.inputsSize())):
            kind = parts.inputsAt(i).type()
            if parts.inputsSize() > 1 and isinstance(kind, torch._C.TensorType) and 0 in (kind.sizes() or ()):
                parts.removeInput(i)
    torch._C._jit_pass_dce(graph)


# the operands that carry weights, per op type (an op's other const inputs are parameters)
WEIGHT_INPUTS = {"linear": ("weight",), "lstm": ("weight_ih", "weight_hh"), "matmul": ("x", "y"), "conv": ("weight",)}


def _pose_decode_ops(block) -> set[int]:
    """ids of the ops between the pose head's last weight-bearing op and the `pose` output: the 6D ->
    matrix decode (normalisations, cross product) and the parent^T @ child products. Rounded to fp16,
    their matrices are off orthonormal by ~1e-3."""
    def inputs(op):
        for value in op.inputs.values():
            yield from (value if isinstance(value, (list, tuple)) else (value,))

    def weighted(op):
        operands = [op.inputs.get(name) for name in WEIGHT_INPUTS.get(op.op_type, ())]
        return any(v is not None and v.op is not None and v.op.op_type.startswith(("const", "constexpr_")) for v in operands)

    def upstream(ops):
        seen, stack = {}, list(ops)
        while stack:
            op = stack.pop()
            for var in inputs(op):
                if var.op is not None and id(var.op) not in seen:
                    seen[id(var.op)] = var.op
                    stack.append(var.op)
        return seen

    pose = next(v for v in block.outputs if v.name == "pose")
    before_pose = upstream([pose.op])
    before_pose[id(pose.op)] = pose.op
    weights = [op for op in before_pose.values() if weighted(op)]
    before_weights = upstream(weights)
    after_weights, stack = set(), list(weights)
    while stack:
        for var in stack.pop().outputs:
            for child in var.child_ops:
                if id(child) not in after_weights:
                    after_weights.add(id(child))
                    stack.append(child)
    return (set(before_pose) & after_weights) - set(before_weights) - {id(op) for op in weights}


def _keeping_pose_decode_fp32(selector):
    """An FP16ComputePrecision op selector: `selector`'s ops in fp16, except the pose decode."""
    decode: dict[int, set[int]] = {}  # per block, found at the pass's first look at it

    def select(op) -> bool:
        block = op.enclosing_block
        if id(block) not in decode:
            decode[id(block)] = _pose_decode_ops(block)
        return selector(op) and id(op) not in decode[id(block)]
    return select


def convert_coreml(step: nn.Module, initial: dict, path: Path, card: dict, target: str, precision: str):
    """Convert and save one .mlpackage of a window StepGraph or an IncrementalStepGraph; the card names
    the graph's states (and so its inputs and outputs). precision: fp32, fp16 or mixed (compute
    precision; I/O stay fp32).

    mixed: fp16 for the networks' heavy ops, fp32 for everything else, so the running translation,
    root height and window state are not rounded to fp16 every frame.
    """
    if target not in TARGETS:
        raise ValueError(f"unknown Core ML target {target!r}; expected one of {TARGETS}")
    ct = _ct()
    in_fp16 = {"fp16": lambda op: True, "mixed": lambda op: op.op_type in FP16_OPS_OF_MIXED}
    compute_precision = (ct.precision.FLOAT32 if precision == "fp32" else ct.transform.FP16ComputePrecision(
        op_selector=_keeping_pose_decode_fp32(in_fp16[precision])))
    # the graph takes its states in the card's order (the runtime's card reader checks the card first)
    specs = tuple(StateSpec(s.input, s.output, s.shape) for s in parse_model_card(card_json(card), path).states)
    example = (torch.zeros(1, IMU_DIM),) + tuple(torch.from_numpy(np.asarray(initial[s.name], np.float32).copy())
                                                 for s in specs)
    with quiet_coremltools(), torch.no_grad():
        if target == "ios17":
            traced = torch.jit.trace(step.eval(), example)
            _without_empty_concat_parts(traced)
            names = ("imu",) + tuple(s.name for s in specs)
            inputs = [ct.TensorType(name=n, shape=tuple(a.shape), dtype=np.float32) for n, a in zip(names, example)]
            outputs = [ct.TensorType(name=n, dtype=np.float32) for n in step_output_names(specs)]
            model = ct.convert(traced, inputs=inputs, outputs=outputs, states=None, convert_to="mlprogram",
                               minimum_deployment_target=ct.target.iOS17, compute_precision=compute_precision)
        else:
            stateful = StatefulStepGraph(step, initial, specs).eval()
            traced = torch.jit.trace(stateful, example[:1])
            _without_empty_concat_parts(traced)
            # Core ML states are float16 only; StatefulStepGraph stores each as two float16 parts
            states = [ct.StateType(wrapped_type=ct.TensorType(shape=tuple(buf.shape), dtype=np.float16), name=name)
                      for name, buf in stateful.named_buffers() if "." not in name]
            inputs = [ct.TensorType(name="imu", shape=(1, IMU_DIM), dtype=np.float32)]
            outputs = [ct.TensorType(name=n, dtype=np.float32) for n in RESULT_OUTPUTS]
            model = ct.convert(traced, inputs=inputs, outputs=outputs, states=states, convert_to="mlprogram",
                               minimum_deployment_target=ct.target.iOS18, compute_precision=compute_precision)
    model.author = AUTHOR
    model.version = str(card["format_version"])
    model.short_description = (f"MobilePoser {card['mode']} step graph, {precision}, "
                               f"{'explicit state tensors' if target == 'ios17' else 'native MLState'}: one call per IMU frame")
    if target == "ios18":
        card = {**card, "mlstate": stateful_states_entry(specs)}
    model.user_defined_metadata[CARD_KEY] = card_json(card)
    return save_mlpackage(model, path)


# coremltools stamps a package with the day it was converted; same input, same bytes needs it gone
CONVERSION_DATE_KEY = "com.github.apple.coremltools.conversion_date"


def save_mlpackage(model, path) -> Path:
    """Save `model` as the package `path`, the same bytes for the same model: coremltools writes the
    conversion date, the metadata map in hash order and random item identifiers in Manifest.json."""
    from coremltools.proto import Model_pb2

    metadata = model.user_defined_metadata
    if CONVERSION_DATE_KEY in metadata:
        del metadata[CONVERSION_DATE_KEY]
    path = Path(path)
    with quiet_coremltools():
        model.save(str(path))
    manifest_path = path / "Manifest.json"
    manifest = json.loads(manifest_path.read_text())
    # an item's identifier is a name for its path: derived from it, not drawn at random
    renamed = {old: str(uuid.uuid5(uuid.NAMESPACE_URL, f"mlpackage:{item['path']}"))
               for old, item in manifest["itemInfoEntries"].items()}
    manifest["itemInfoEntries"] = {renamed[old]: item for old, item in manifest["itemInfoEntries"].items()}
    manifest["rootModelIdentifier"] = renamed[manifest["rootModelIdentifier"]]
    root = path / "Data" / manifest["itemInfoEntries"][manifest["rootModelIdentifier"]]["path"]
    spec = Model_pb2.Model()
    spec.ParseFromString(root.read_bytes())
    root.write_bytes(spec.SerializeToString(deterministic=True))
    manifest_path.write_text(json.dumps(manifest, indent=4, sort_keys=True) + "\n")
    return path
