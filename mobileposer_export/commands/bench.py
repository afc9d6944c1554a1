"""`mpx bench`: the 60 Hz latency benchmark, JSON out."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, check_output_path, json_text

from mobileposer_export.bench.latency import bench_workdir, format_table, prepare_artifacts, run_bench, select_artifacts
from mobileposer_export.defaults import GOLDEN_DIR, resolve_checkpoint, resolve_skeleton_for
from mobileposer_export.progress import frame_progress
from mobileposer_export.cli_options import PickedFormat, PickedMode, PickedPrecision

DEMO_PLAN = GOLDEN_DIR / "plans" / "demo_stream_mixed.json"


def bench_command(
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Checkpoint for the torch baseline (and the exports); default: the bundled demo."),
    skeleton: Optional[Path] = typer.Option(None, "--skeleton", help="Skeleton JSON."),
    artifacts: Optional[Path] = typer.Option(None, "--artifacts", help="An export directory (manifest.json: its fp32, int8 and mixed ONNX graphs, or the one --mode/--precision/--format pick) or one .onnx/.ort; default: export fp32, int8 and the demo's mixed plan now."),
    mode: PickedMode = None,
    precision: PickedPrecision = None,
    fmt: PickedFormat = None,
    threads: int = typer.Option(1, "--threads", help="Threads for every engine (torch and onnxruntime)."),
    frames: int = typer.Option(600, "--frames", help="Timed frames per engine, after 30 warm-up frames."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON to this file."),
    memory: bool = typer.Option(True, "--memory/--no-memory", help="Measure peak RSS per config in a child process."),
):
    """Per-frame latency: the release's eager torch compat pipeline against ONNX fp32 stream and
    compat, int8 stream and the best mixed plan, each with and without physics, interleaved in one process.

    Example: mpx bench --checkpoint golden/checkpoints/demo.pt --frames 600 --json bench.json
    """
    if json_out is not None:
        check_output_path(json_out, (checkpoint, skeleton, artifacts), option="--json")
    if artifacts is None and (mode, precision, fmt) != (None, None, None):
        raise InputError(None, "--mode" if mode else "--precision" if precision else "--format",
                         "picks from an export; give --artifacts FILE_OR_DIR")
    ckpt = resolve_checkpoint(checkpoint)
    sk = resolve_skeleton_for(ckpt, skeleton)
    with bench_workdir() as tmp:
        if artifacts is not None and artifacts.is_dir() and (mode, precision, fmt) == (None, None, None):
            chosen = select_artifacts(artifacts)
        elif artifacts is not None:
            chosen = _picked(artifacts, mode, precision, fmt)
        else:
            plan = DEMO_PLAN if DEMO_PLAN.exists() and checkpoint is None else None
            chosen = prepare_artifacts(ckpt, sk, Path(tmp), plan)
        report = run_bench(ckpt, sk, chosen, threads=threads, frames=frames, measure_memory=memory,
                           progress=lambda it: frame_progress(it, "bench", total=len(it)))
    typer.echo(format_table(report))
    if json_out is not None:
        atomic_write(json_out, lambda p: p.write_text(json_text(report)))
        typer.echo(f"wrote {json_out}")


def _picked(artifacts: Path, mode, precision, fmt) -> dict[str, tuple[Path, str, str]]:
    """The one ONNX graph a file is, or --mode/--precision/--format pick from a directory, named as
    select_artifacts names its configs."""
    from reference_runtime.artifacts.card import resolve_artifact
    from reference_runtime.runner import Runner

    path = resolve_artifact(artifacts, mode, precision, fmt).path
    runner = Runner(path, warmup_frames=0)  # its mode and measured precision
    return {f"onnx-{runner.precision}-{runner.mode}": (path, runner.precision, runner.mode)}


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_command)
