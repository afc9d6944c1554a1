"""`mpx inspect`: what an exported artifact holds."""

from __future__ import annotations

from pathlib import Path


import typer

from reference_runtime.io.files import print_json
from mobileposer_export.cli_options import JsonFlag, PickedFormat, PickedMode, PickedPrecision


def _table(items: list[dict]) -> list[str]:
    return [f"  {i['name']:16} {str(tuple(i['shape'])):14} {i['dtype']}" for i in items]


def inspect(
    artifact: Path = typer.Argument(..., help="A .onnx, .ort or .mlpackage written by mpx export, or an export directory."),
    mode: PickedMode = None,
    precision: PickedPrecision = None,
    fmt: PickedFormat = None,
    as_json: JsonFlag = False,
):
    """Model card, inputs, outputs, states, op histogram, op precisions, size and sha256 of an artifact.

    Examples:
      mpx inspect exports/demo/stream_fp32_ios18.mlpackage
      mpx inspect exports/demo --mode compat --precision int8 --format ort --json
    """
    from reference_runtime.artifacts.card import ARTIFACT_FORMATS, resolve_artifact

    from mobileposer_export.export.inspection import inspect_artifact

    info = inspect_artifact(resolve_artifact(artifact, mode, precision, fmt, tuple(ARTIFACT_FORMATS)).path)
    if as_json:
        print_json(info)
        return
    card = info["model_card"]
    lines = [f"{info['path']}  ({info['format']}, {info['bytes'] / 1e6:.2f} MB)", f"sha256: {info['sha256']}"]
    if info["format"] == "coreml":
        lines.append(f"author: {info['author']}; version: {info['version']}; {info['short_description']}")
    lines.append(f"mode: {card['mode']}  precision: {info['precision']} (measured)  window: {card['window']} "
                 f"(output index {card['output_index']})  fps: {card['fps']}  floor_y: {card['floor_y']:.4f}")
    lines.append(f"skeleton: {card['skeleton']['name']}  source checkpoint sha256: {str(card.get('source_checkpoint_sha256') or 'not recorded')[:16]}")
    lines += ["inputs:"] + _table(info["inputs"]) + ["outputs:"] + _table(info["outputs"])
    if info.get("mlstates"):
        lines += ["Core ML states (MLState, float16 high+low parts):"] + _table(info["mlstates"])
    lines.append("states (runner loop):")
    lines += [f"  {s['input']:16} -> {s['output']:16} {str(tuple(s['shape'])):14} {s['dtype']}" for s in info["states"]]
    lines.append("ops: " + ", ".join(f"{k} {v}" for k, v in info["ops"].items()))
    if info["op_precision"]:
        lines.append("op output precision: " + ", ".join(f"{k} {v}" for k, v in info["op_precision"].items()))
    if info["weight_precision"]:
        lines.append("weight precision: " + ", ".join(f"{k} {v}" for k, v in info["weight_precision"].items()))
    lines.append("exporter versions: " + ", ".join(f"{k} {v}" for k, v in card["exporter_versions"].items()))
    lines += [f"warning: {w}" for w in info.get("warnings", ())]
    typer.echo("\n".join(lines))


def register(app: typer.Typer) -> None:
    app.command()(inspect)
