"""Typed precision and quantization configuration, shared by the exporter and the runtime.

`Precision` names every precision an artifact can have or `mpx export --precision` can ask for; the
tuples below are the one definition of each list of them. `QuantizationPlan` is a per-node plan
resolved as coremltools' OptimizationConfig is (op name, else op type, else the global default),
read from and written to the plan JSON (format mpx-precision-plan v2) by load_plan / write_plan.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Iterable, Mapping

from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, read_json


class Precision(StrEnum):
    FP32 = "fp32"
    FP16 = "fp16"
    INT8 = "int8"                # ONNX: dynamic int8 LSTMs; asked of Core ML: coreml-w8
    INT8_STATIC = "int8-static"  # ONNX QDQ, calibrated
    MIXED = "mixed"              # ONNX: per node by a plan; Core ML: fp16 networks
    COREML_W8 = "coreml-w8"      # Core ML weight compressions of a converted fp32 package
    COREML_P6 = "coreml-p6"
    COREML_P4 = "coreml-p4"

    @classmethod
    def parse(cls, value, allowed: Iterable[Precision], source=None, field: str = "--precision") -> Precision:
        """`value` as a Precision from `allowed`, else a one-line InputError naming `field`."""
        allowed = tuple(allowed)
        if value not in allowed:
            raise InputError(source, field, f"expected one of {', '.join(allowed)}, got {value!r}")
        return cls(value)

    @property
    def onnx_form(self) -> Precision | None:
        """The ONNX artifact `mpx export --precision self` makes (None: none in ONNX)."""
        return self if self in ONNX_PRECISIONS else None

    @property
    def coreml_form(self) -> Precision | None:
        """The Core ML artifact `mpx export --precision self` makes (None: none in Core ML)."""
        if self is Precision.INT8:
            return Precision.COREML_W8
        return self if self in COREML_CONVERTED + COREML_COMPRESSIONS else None


# what a .onnx / .ort graph can be, as measured from it (artifacts/precision.py)
ONNX_PRECISIONS = (Precision.FP32, Precision.FP16, Precision.INT8, Precision.INT8_STATIC, Precision.MIXED)
# what mpx quantize makes of an fp32 .onnx
ONNX_QUANTIZED = ONNX_PRECISIONS[1:]
# Core ML packages made by ct.convert's compute precision; the compressions start from the fp32 one
COREML_CONVERTED = (Precision.FP32, Precision.FP16, Precision.MIXED)
COREML_COMPRESSIONS = (Precision.COREML_W8, Precision.COREML_P6, Precision.COREML_P4)
# what mpx quantize accepts, and what mpx export --precision accepts
QUANTIZE_PRECISIONS = ONNX_QUANTIZED + COREML_COMPRESSIONS
EXPORT_PRECISIONS = tuple(Precision)
# what a plan may give one node
NODE_PRECISIONS = (Precision.FP32, Precision.FP16, Precision.INT8)

PLAN_FORMAT = "mpx-precision-plan"
PLAN_FORMAT_VERSION = 2  # 2: int8 nodes get per-channel weights (1: per tensor), so v1 plans would not reproduce
_PLAN_KEYS = ("format", "format_version", "default", "op_types", "nodes")


@dataclass(frozen=True)
class QuantizationPlan:
    """Which precision each weight-bearing node gets: its name in `nodes`, else its op type in
    `op_types`, else `default`. `provenance` (what the search was given: source_sha256, budget,
    margin, search_limits) and `results` (what it measured) are kept as written, in their order,
    before and after the precisions."""
    nodes: Mapping[str, Precision]
    op_types: Mapping[str, Precision] = field(default_factory=dict)
    default: Precision = Precision.FP32
    provenance: Mapping[str, object] = field(default_factory=dict)
    results: Mapping[str, object] = field(default_factory=dict)
    source: Path | None = None  # the file it was read from, named by errors

    def precision_for(self, name: str, op_type: str) -> Precision:
        return self.nodes.get(name) or self.op_types.get(op_type) or self.default

    def resolved(self, graph_nodes: Iterable[tuple[str, str]]) -> dict[str, Precision]:
        """What the plan gives each (name, op type) of a graph: the nodes it names, in its order,
        then those its op-type and global rules make other than fp32 (unlisted nodes read as fp32)."""
        out = dict(self.nodes)
        for name, op_type in graph_nodes:
            if name not in out and (precision := self.precision_for(name, op_type)) is not Precision.FP32:
                out[name] = precision
        return out

    def to_json(self) -> dict:
        """The plan file's object, keys in the order mpx quantize --auto has always written them."""
        rules = {}
        if self.default is not Precision.FP32:
            rules["default"] = self.default.value
        if self.op_types:
            rules["op_types"] = {k: v.value for k, v in self.op_types.items()}
        return {"format": PLAN_FORMAT, "format_version": PLAN_FORMAT_VERSION, **self.provenance, **rules,
                "nodes": {k: v.value for k, v in self.nodes.items()}, **self.results}

    @classmethod
    def from_json(cls, raw, source=None) -> QuantizationPlan:
        """A plan object (as to_json writes it) checked field by field; format and format_version are
        checked by load_plan, so a bare {"nodes": ...} is a plan here too."""
        if not isinstance(raw, Mapping):
            raise InputError(source, None, f"expected a JSON object, got {type(raw).__name__}")

        def precisions(key: str) -> dict[str, Precision]:
            value = raw.get(key, {})
            if not isinstance(value, Mapping):
                raise InputError(source, key, f"expected an object mapping names to {', '.join(NODE_PRECISIONS)}")
            return {str(k): Precision.parse(v, NODE_PRECISIONS, source, f"{key}.{k}") for k, v in value.items()}

        if "nodes" not in raw:
            raise InputError(source, "nodes", "missing: expected an object mapping node names to precisions")
        nodes, op_types = precisions("nodes"), precisions("op_types")
        default = Precision.parse(raw.get("default", "fp32"), NODE_PRECISIONS, source, "default")
        keys = list(raw)
        split = keys.index("nodes")
        provenance = {k: raw[k] for k in keys[:split] if k not in _PLAN_KEYS}
        results = {k: raw[k] for k in keys[split:] if k not in _PLAN_KEYS}
        return cls(nodes, op_types, default, provenance, results, None if source is None else Path(source))

    @classmethod
    def of(cls, plan) -> QuantizationPlan:
        """`plan` itself, or a plan object given as a mapping (as a search builds its candidates)."""
        return plan if isinstance(plan, QuantizationPlan) else cls.from_json(plan)


def load_plan(path) -> QuantizationPlan:
    path = Path(path)
    raw = read_json(path, "plan")
    if not isinstance(raw, dict) or raw.get("format") != PLAN_FORMAT:
        raise InputError(path, "format", f"expected {PLAN_FORMAT!r}: a plan written by mpx quantize --auto")
    if raw.get("format_version") != PLAN_FORMAT_VERSION:
        raise InputError(path, "format_version", f"expected {PLAN_FORMAT_VERSION}, got {raw.get('format_version')!r}; "
                                                 "write the plan again with mpx quantize --auto")
    return QuantizationPlan.from_json(raw, path)


def plan_bytes(plan: QuantizationPlan) -> bytes:
    return (json.dumps(plan.to_json(), indent=1) + "\n").encode()


def write_plan(path, plan: QuantizationPlan) -> Path:
    """The plan file, atomically; the same plan gives the same bytes."""
    data = plan_bytes(plan)
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))
