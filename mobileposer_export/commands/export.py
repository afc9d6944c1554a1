"""`mpx export`: ONNX (+ .ort) and Core ML step graphs of a checkpoint, with a manifest."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from reference_runtime.io.files import print_json

from mobileposer_export.defaults import resolve_checkpoint, resolve_skeleton_for


def export(
    checkpoint: Optional[Path] = typer.Argument(None, help="Checkpoint (release, Lightning or ours); default: the bundled demo."),
    out: Path = typer.Option(..., "--out", help="Export directory DIR: new or empty (written atomically; holds manifest.json)."),
    force: bool = typer.Option(False, "--force", help="Replace an earlier export in DIR: only the files its manifest lists; other files are kept."),
    skeleton: Optional[Path] = typer.Option(None, "--skeleton", help="Skeleton JSON baked into the graphs (rest feet, floor)."),
    mode: str = typer.Option("stream,compat", "--mode", help="Comma-separated online modes: stream, compat, incremental (carried forward state, --lookahead frames ahead)."),
    lookahead: Optional[int] = typer.Option(None, "--lookahead", help="incremental only: frames between the newest input and the output, 0-4 (default 4, the release's latency)."),
    fmt: str = typer.Option("onnx,coreml", "--format", help="Comma-separated formats: onnx (also writes .ort), coreml."),
    precision: str = typer.Option("fp32", "--precision", help="Comma-separated: fp32, fp16, int8 (ONNX dynamic + Core ML w8), int8-static (ONNX), mixed (ONNX by --plan, Core ML fp16 networks), coreml-w8, coreml-p6, coreml-p4."),
    plan: Optional[Path] = typer.Option(None, "--plan", help="Per-node precision plan (mpx quantize --auto) for ONNX mixed."),
    calibration: Optional[List[Path]] = typer.Option(None, "--calibration", help="Calibration .npz sequences for int8-static (default: procedural)."),
    as_json: bool = typer.Option(False, "--json", help="Print the manifest as JSON instead of a table."),
):
    """Export the online step graphs of a checkpoint.

    DIR must be new or empty: mpx export never writes into another directory, and replaces an earlier
    export only with --force (and then only that export's own files). One export at a time may write DIR.

    Examples:
      mpx export golden/checkpoints/demo.pt --out exports/demo --format onnx,coreml --precision fp32,fp16
      mpx export --out exports/q --mode stream --precision fp32,int8,mixed --plan golden/plans/demo_stream_mixed.json
      mpx export --out exports/inc --mode incremental --lookahead 2 --format onnx --precision fp32,int8
    """
    import torch

    from reference_runtime.artifacts.config import EXPORT_PRECISIONS
    from reference_runtime.constants import ONLINE_MODES

    from mobileposer_export.export.pipeline import FORMATS, export_artifacts, parse_list

    torch.set_num_threads(1)
    modes = parse_list(mode, ONLINE_MODES, "--mode")
    formats = parse_list(fmt, FORMATS, "--format")
    precisions = parse_list(precision, EXPORT_PRECISIONS, "--precision")
    ckpt = resolve_checkpoint(checkpoint)
    skel = resolve_skeleton_for(ckpt, skeleton)
    report = export_artifacts(ckpt, skel, out, modes, formats, precisions, progress=not as_json, plan_path=plan,
                              calibration_paths=calibration, force=force, lookahead=lookahead)
    if as_json:
        print_json({"out": str(out), "seconds": round(report.total_seconds, 2), **report.manifest})
        return
    typer.echo(f"{'artifact':36} {'state':9} {'MB':>8} {'s':>6}  sha256")
    for entry in report.manifest["artifacts"]:
        seconds = report.seconds.get(entry["path"], 0.0)
        typer.echo(f"{entry['path']:36} {entry['state']:9} {entry['bytes'] / 1e6:8.2f} {seconds:6.1f}  {entry['sha256'][:16]}")
    typer.echo(f"wrote {out}/manifest.json ({len(report.manifest['artifacts'])} artifacts, {report.total_seconds:.1f} s)")


def register(app: typer.Typer) -> None:
    app.command()(export)
