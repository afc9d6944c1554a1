"""`mpx bench`: the 60 Hz latency benchmark, JSON out."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, check_output_path, json_text

from mobileposer_export.bench.latency import (
    bench_workdir, format_table, prepare_artifacts, run_bench, select_artifacts, thread_counts,
)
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
    threads: str = typer.Option("1", "--threads", help="Threads for every engine (torch and onnxruntime); several, "
                                                     "comma-separated (1,2), each run with its own baseline."),
    frames: int = typer.Option(600, "--frames", help="Timed frames per engine, after 30 warm-up frames."),
    burst: int = typer.Option(1, "--burst", help="Frames each engine runs per turn: 1 times every frame right after "
                                                 "every other engine's (cold caches, as a device idling between 60 Hz "
                                                 "frames sees them); 60 times each back to back, its weights in cache "
                                                 "(what the graph costs when nothing else runs)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON to this file."),
    memory: bool = typer.Option(True, "--memory/--no-memory", help="Measure peak RSS per config in a child process."),
):
    """Per-frame latency: the release's eager torch compat pipeline against ONNX fp32 stream and
    compat, int8 stream, the best mixed plan and incremental fp32 / int8 (L = 4), each with and without
    physics, and the eager torch incremental mode, interleaved in one process per thread count. Each
    config's multiply-adds per frame and its floor (over a measured matrix product) come with it.

    Examples:
      mpx bench --checkpoint golden/checkpoints/demo.pt --frames 600 --json bench.json
      mpx bench --threads 1,2 --no-memory
      mpx bench --burst 60 --no-memory
    """
    if json_out is not None:
        check_output_path(json_out, (checkpoint, skeleton, artifacts), option="--json")
    if artifacts is None and (mode, precision, fmt) != (None, None, None):
        raise InputError(None, "--mode" if mode else "--precision" if precision else "--format",
                         "picks from an export; give --artifacts FILE_OR_DIR")
    counts = _thread_list(threads)
    if burst < 1:
        raise InputError(None, "--burst", f"expected at least 1 frame per turn, got {burst}")
    ckpt = resolve_checkpoint(checkpoint)
    sk = resolve_skeleton_for(ckpt, skeleton)
    skipped: list[str] = []
    with bench_workdir() as tmp:
        if artifacts is not None and artifacts.is_dir() and (mode, precision, fmt) == (None, None, None):
            chosen = select_artifacts(artifacts)
        elif artifacts is not None:
            chosen = _picked(artifacts, mode, precision, fmt)
        else:
            plan = DEMO_PLAN if DEMO_PLAN.exists() and checkpoint is None else None
            chosen, skipped = prepare_artifacts(ckpt, sk, Path(tmp), plan)
        report = run_bench(ckpt, sk, chosen, threads=counts, frames=frames, measure_memory=memory, skipped=skipped,
                           burst=burst, progress=lambda it: frame_progress(it, "bench", total=len(it)))
    typer.echo(format_table(report))
    if json_out is not None:
        atomic_write(json_out, lambda p: p.write_text(json_text(report)))
        typer.echo(f"wrote {json_out}")


def _thread_list(text: str) -> tuple[int, ...]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items or not all(t.isdigit() for t in items):
        raise InputError(None, "--threads", f"expected a thread count or comma-separated counts (1,2), got {text!r}")
    return thread_counts(tuple(int(t) for t in items))


def _picked(artifacts: Path, mode, precision, fmt) -> dict[str, tuple[Path, str, str]]:
    """The one ONNX graph a file is, or --mode/--precision/--format pick from a directory, named as
    select_artifacts names its configs."""
    from reference_runtime.artifacts.card import resolve_artifact
    from reference_runtime.runner import Runner

    path = resolve_artifact(artifacts, mode, precision, fmt).path
    runner = Runner(path, mode=mode, warmup_frames=0)  # its mode (checked against --mode) and measured precision
    return {f"onnx-{runner.precision}-{runner.mode}": (path, runner.precision, runner.mode)}


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_command)
