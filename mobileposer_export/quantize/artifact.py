"""One quantized artifact from an fp32 one, by its Precision; used by `mpx quantize` and `mpx export`."""

from __future__ import annotations

import tempfile
from pathlib import Path

from reference_runtime.artifacts.config import COREML_COMPRESSIONS, QUANTIZE_PRECISIONS, Precision, load_plan
from reference_runtime.errors import InputError


def check_onnx_source(source: Path) -> None:
    """A readable ONNX step graph with its model card, before any quantizer sees it."""
    import onnx

    from mobileposer_export.quantize.onnx_quant import _card

    try:
        model = onnx.load(str(source), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError and friends
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(source, None, f"not a readable ONNX model (truncated or corrupt?): {first}") from None
    try:
        _card(model, source)
    except InputError as exc:
        raise InputError(source, exc.field, exc.problem) from None


def check_replaceable_package(out: Path) -> None:
    """An existing --out package is replaced whole, so only one this tool wrote (its model card reads)
    holding nothing but what its Manifest.json lists (a user's file put inside would go with it)."""
    import json

    from reference_runtime.backends.coreml import model_card

    if out.suffix != ".mlpackage" or not out.is_dir():
        raise InputError(out, "--out", "exists and is not an .mlpackage; refusing to replace it")
    try:
        model_card(out)
    except InputError:
        raise InputError(out, "--out", "is not a package this tool wrote (no model card it reads); "
                                       "refusing to replace it") from None
    try:
        items = json.loads((out / "Manifest.json").read_text())["itemInfoEntries"].values()
        listed = [out / "Manifest.json", *(out / "Data" / item["path"] for item in items)]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise InputError(out / "Manifest.json", "itemInfoEntries", "expected the package's items, each with a path; "
                                                                   "refusing to replace it") from None
    for path in sorted(out.rglob("*")):
        if not path.is_dir() and not any(path == p or path.is_relative_to(p) for p in listed):
            raise InputError(out, "--out", f"holds {path.relative_to(out)}, which its Manifest.json does not list; "
                                           "refusing to replace it")


def check_float_source(source: Path, precision: Precision | None) -> None:
    """The quantizers start from fp32 weights: another source would come out as a graph its card does
    not describe. One exception: int8 from a dynamic-int8 graph re-stores its weights (signed int8
    weights, as older exports hold them, become uint8 + 128), the one thing that quantizer changes there.
    precision None: the --auto plan, which measures each layer against the fp32 graph."""
    from reference_runtime.artifacts.precision import measure_artifact

    measured = measure_artifact(source).precision
    if measured != "fp32" and not (precision is Precision.INT8 and measured == "int8"):
        raise InputError(source, None, f"measures {measured}; {precision or 'a plan'} is made from an fp32 step graph"
                                       + (" (or, to re-store its weights, int8 from int8)" if precision is Precision.INT8 else ""))


def _onnx_quantizer(precision: Precision, plan_path, sequence_paths):
    """The function writing `precision` from an fp32 .onnx (src, dst)."""
    from mobileposer_export.quantize import onnx_quant

    if precision is Precision.INT8_STATIC:
        from mobileposer_export.quantize.calibration import sequences_from
        return lambda src, dst: onnx_quant.quantize_int8_static(src, dst, sequences_from(sequence_paths))
    if precision is Precision.MIXED:
        if plan_path is None:
            raise InputError(None, "--plan", "--precision mixed needs --plan PLAN.json (write one with --auto)")
        plan = load_plan(plan_path)
        return lambda src, dst: onnx_quant.apply_plan(src, dst, plan)
    return {Precision.FP16: onnx_quant.convert_fp16, Precision.INT8: onnx_quant.quantize_int8_dynamic}[precision]


def quantize_artifact(source: Path, out: Path, precision, plan_path=None, sequence_paths=None) -> Path:
    """`out` as `source` (fp32 .onnx or .mlpackage) in `precision`, written whole or not at all."""
    precision = Precision.parse(precision, QUANTIZE_PRECISIONS)
    if precision in COREML_COMPRESSIONS:
        from mobileposer_export.quantize.coreml_quant import compress_mlpackage

        from reference_runtime.backends.coreml_mil import measure_precision

        if source.suffix != ".mlpackage":
            raise InputError(source, None, f"{precision} needs an fp32 .mlpackage")
        measured = measure_precision(source).precision  # from w8 it wrote a card saying p6 over w8 weights
        if measured != "fp32":
            raise InputError(source, None, f"measures {measured}; {precision} is made from an fp32 package")
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        return compress_mlpackage(source, out, precision)
    if source.suffix != ".onnx":
        raise InputError(source, None, f"{precision} needs an fp32 .onnx step graph")
    check_float_source(source, precision)
    quantize = _onnx_quantizer(precision, plan_path, sequence_paths)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=Path(out).resolve().parent) as tmp:
        staged = Path(tmp) / Path(out).name
        quantize(source, staged)
        staged.replace(out)
    return Path(out)
