"""`mpx export`: every requested artifact of one checkpoint into DIR, with DIR/manifest.json, atomically."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from reference_runtime.constants import ONLINE_MODES
from reference_runtime.errors import InputError
from reference_runtime.skeleton import Skeleton

from ..checkpoints import Checkpoint
from ..progress import frame_progress
from .card import build_model_card
from .manifest import MANIFEST_NAME, artifact_entry
from .step_graph import StepGraph, initial_states

FORMATS = ("onnx", "coreml")
# What each --precision value produces per format (None: not made in that format).
PRECISIONS = ("fp32", "fp16", "int8", "int8-static", "mixed", "coreml-w8", "coreml-p6", "coreml-p4")
ONNX_FORM = {"fp32": "fp32", "fp16": "fp16", "int8": "int8", "int8-static": "int8-static", "mixed": "mixed"}
COREML_FORM = {"fp32": "fp32", "fp16": "fp16", "int8": "coreml-w8", "mixed": "mixed", "coreml-w8": "coreml-w8",
               "coreml-p6": "coreml-p6", "coreml-p4": "coreml-p4"}
COREML_CONVERTED = ("fp32", "fp16", "mixed")  # by ct.convert's compute precision; the rest compress fp32


def parse_list(value: str, allowed: tuple[str, ...], option: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise InputError(None, option, f"expected a comma-separated list from {', '.join(allowed)}; got nothing")
    unknown = [v for v in items if v not in allowed]
    if unknown:
        raise InputError(None, option, f"unknown value(s) {', '.join(unknown)}; expected some of {', '.join(allowed)}")
    return list(dict.fromkeys(items))


@dataclass
class ExportReport:
    manifest: dict
    seconds: dict[str, float] = field(default_factory=dict)  # artifact path -> seconds to build it
    total_seconds: float = 0.0


def _common_card(checkpoint: Checkpoint, skeleton: Skeleton, modes, precisions) -> dict:
    card = build_model_card(mode=modes[0], precision=precisions[0], checkpoint_sha256=checkpoint.sha256,
                            skeleton=skeleton)
    # the manifest's card covers every artifact; each artifact's own card names its one mode and precision
    card["mode"] = list(modes)
    card["precision"] = list(precisions)
    return card


def export_artifacts(checkpoint: Checkpoint, skeleton: Skeleton, out_dir, modes=ONLINE_MODES,
                     formats=FORMATS, precisions=("fp32",), progress: bool = True, plan_path=None,
                     calibration_paths=None) -> ExportReport:
    """Build every artifact in a temporary directory beside out_dir, then rename it into place.

    Quantized artifacts are made from the fp32 ones (built in staging/.fp32 when fp32 itself was not
    asked for); `plan_path` is the per-node plan for ONNX `mixed`.
    """
    out_dir = Path(out_dir)
    if "onnx" in formats and "mixed" in precisions and plan_path is None:
        raise InputError(None, "--plan", "--precision mixed needs --plan PLAN.json for ONNX (write one with mpx quantize --auto)")
    if not any((f == "onnx" and p in ONNX_FORM) or (f == "coreml" and p in COREML_FORM) for f in formats for p in precisions):
        raise InputError(None, "--precision", f"none of {', '.join(precisions)} exists in format(s) {', '.join(formats)}")
    if out_dir.exists() and not (out_dir.is_dir() and ((out_dir / MANIFEST_NAME).is_file() or not any(out_dir.iterdir()))):
        raise InputError(out_dir, None, "exists and is not an earlier export (no manifest.json); refusing to overwrite it")
    source_sha = checkpoint.sha256 or "unknown"
    if not checkpoint.sha256:
        checkpoint = Checkpoint(checkpoint.state_dict, checkpoint.kind, checkpoint.path, source_sha, checkpoint.metadata)
    model = checkpoint.build_model()
    initial = initial_states(skeleton)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.export-", dir=out_dir.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(staging, 0o777 & ~umask)  # mkdtemp makes it private; the export is an ordinary directory
    tasks: list[tuple[str, Callable[[], list[dict]]]] = []
    steps = {mode: StepGraph(model, skeleton, mode, pruned=True).eval() for mode in modes}

    def card_for(mode, precision):
        return build_model_card(mode=mode, precision=precision, checkpoint_sha256=source_sha, skeleton=skeleton)

    base_dir = staging / ".fp32"

    def fp32_path(mode, suffix):
        """Where the fp32 artifact a quantized one is derived from lives (in the export or aside)."""
        return (staging if "fp32" in precisions else base_dir) / f"{mode}_fp32{suffix}"

    def onnx_task(mode, precision):
        from .onnx_export import convert_to_ort, export_onnx
        entries = []
        source = fp32_path(mode, ".onnx")
        if not source.exists():
            source.parent.mkdir(exist_ok=True)
            export_onnx(steps[mode], initial, source, card_for(mode, "fp32"))
        path = staging / f"{mode}_{precision}.onnx"
        if precision != "fp32":
            from ..commands.quantize import quantize_artifact
            quantize_artifact(source, path, precision, plan_path=plan_path, sequence_paths=calibration_paths)
        ort_path, config = convert_to_ort(path, staging / f"{mode}_{precision}.ort")
        entries.append(artifact_entry(staging, path, "onnx", precision, mode, "explicit"))
        entries.append(artifact_entry(staging, ort_path, "ort", precision, mode, "explicit", required_operators=config))
        return entries

    def coreml_task(mode, precision, target, state):
        from .coreml_export import convert_coreml
        path = staging / f"{mode}_{precision}_{target}.mlpackage"
        if precision in COREML_CONVERTED:
            convert_coreml(steps[mode], initial, skeleton, path, card_for(mode, precision), target, precision)
        else:
            from ..quantize.coreml_quant import compress_mlpackage
            source = fp32_path(mode, f"_{target}.mlpackage")
            if not source.exists():
                source.parent.mkdir(exist_ok=True)
                convert_coreml(steps[mode], initial, skeleton, source, card_for(mode, "fp32"), target, "fp32")
            compress_mlpackage(source, path, precision)
        return [artifact_entry(staging, path, "coreml", precision, mode, state, target=target)]

    for mode in modes:
        for requested in precisions:
            if "onnx" in formats and requested in ONNX_FORM:
                precision = ONNX_FORM[requested]
                tasks.append((f"{mode}_{precision}.onnx + .ort", lambda m=mode, p=precision: onnx_task(m, p)))
            if "coreml" in formats and requested in COREML_FORM:
                precision = COREML_FORM[requested]
                for target, state in (("ios17", "explicit"), ("ios18", "mlstate")):
                    tasks.append((f"{mode}_{precision}_{target}.mlpackage",
                                  lambda m=mode, p=precision, t=target, st=state: coreml_task(m, p, t, st)))
    tasks = list(dict(tasks).items())  # int8 and coreml-w8 both asked for: build the package once

    started = time.perf_counter()
    seconds: dict[str, float] = {}
    artifacts: list[dict] = []
    try:
        for label, task in frame_progress(tasks, "export", total=len(tasks)) if progress else tasks:
            t0 = time.perf_counter()
            entries = task()
            for entry in entries:
                seconds[entry["path"]] = time.perf_counter() - t0
            artifacts.extend(entries)
        shutil.rmtree(base_dir, ignore_errors=True)
        manifest = {"artifacts": artifacts, "model_card": _common_card(checkpoint, skeleton, list(modes), list(precisions))}
        (staging / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n")
        _replace_dir(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return ExportReport(manifest, seconds, time.perf_counter() - started)


def _replace_dir(staging: Path, out_dir: Path) -> None:
    """Rename staging onto out_dir; an earlier export there is moved aside first and removed after."""
    if not out_dir.exists():
        staging.rename(out_dir)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
    old.rmdir()
    out_dir.rename(old)
    try:
        staging.rename(out_dir)
    except BaseException:
        old.rename(out_dir)
        raise
    shutil.rmtree(old, ignore_errors=True)
