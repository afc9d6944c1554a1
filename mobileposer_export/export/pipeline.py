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
PRECISIONS = ("fp32", "fp16")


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
                     formats=FORMATS, precisions=("fp32",), progress: bool = True) -> ExportReport:
    """Build every artifact in a temporary directory beside out_dir, then rename it into place."""
    out_dir = Path(out_dir)
    if "onnx" in formats and "fp16" in precisions:
        raise InputError(None, "--precision", "ONNX fp16 is not produced yet (it belongs to the quantization work); "
                                              "ask for --format coreml with fp16, or fp32 for ONNX")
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

    for mode in modes:
        for precision in precisions:
            if "onnx" in formats:
                def onnx_task(mode=mode, precision=precision):
                    from .onnx_export import convert_to_ort, export_onnx
                    onnx_path = staging / f"{mode}_{precision}.onnx"
                    export_onnx(steps[mode], initial, onnx_path, card_for(mode, precision))
                    ort_path, config = convert_to_ort(onnx_path, staging / f"{mode}_{precision}.ort")
                    return [artifact_entry(staging, onnx_path, "onnx", precision, mode, "explicit"),
                            artifact_entry(staging, ort_path, "ort", precision, mode, "explicit",
                                           required_operators=config)]
                tasks.append((f"{mode}_{precision}.onnx + .ort", onnx_task))
            if "coreml" in formats:
                for target, state in (("ios17", "explicit"), ("ios18", "mlstate")):
                    def coreml_task(mode=mode, precision=precision, target=target, state=state):
                        from .coreml_export import convert_coreml
                        path = staging / f"{mode}_{precision}_{target}.mlpackage"
                        convert_coreml(steps[mode], initial, skeleton, path, card_for(mode, precision), target, precision)
                        return [artifact_entry(staging, path, "coreml", precision, mode, state, target=target)]
                    tasks.append((f"{mode}_{precision}_{target}.mlpackage", coreml_task))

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
