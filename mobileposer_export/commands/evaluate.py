"""`mpx evaluate`: accuracy of a checkpoint on held-out procedural sequences, per device count."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from reference_runtime.constants import ONLINE_MODES
from reference_runtime.errors import InputError
from reference_runtime.io import atomic_write

from ..defaults import resolve_checkpoint
from ..evaluation import evaluate as run_evaluation
from ..progress import frame_progress


def format_table(result: dict) -> str:
    header = (f"{'mode':8} {'devices':>7} {'MPJPE cm':>9} {'standing':>9} {'ratio':>6} {'1s tran cm':>11} "
              f"{'zero-vel':>9} {'ratio':>6} {'contact %':>10} {'pass':>5}")
    lines = [header, "-" * len(header)]
    for mode, groups in result["modes"].items():
        for n, g in groups.items():
            lines.append(f"{mode:8} {n:>7} {g['mpjpe']:9.2f} {g['mpjpe_baseline']:9.2f} {g['mpjpe_ratio']:6.2f} "
                         f"{g['tran']:11.2f} {g['tran_baseline']:9.2f} {g['tran_ratio']:6.2f} {g['contact']:10.1f} "
                         f"{'yes' if g['passes'] else 'NO':>5}")
    return "\n".join(lines)


def evaluate(
    checkpoint: Path = typer.Option(None, help="Checkpoint (default: the bundled demo checkpoint)."),
    modes: str = typer.Option("stream,compat", help="Comma-separated online modes of the float reference."),
    sequences: int = typer.Option(8, min=1, help="Held-out sequences per device-count group."),
    seconds: float = typer.Option(15.0, min=3.0, help="Length of each held-out sequence (s)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    out: Path = typer.Option(None, help="Also write the JSON result to this file."),
    check: bool = typer.Option(False, help="Exit 1 unless every group meets the targets "
                                           "(MPJPE and 1 s translation <= 50% of baseline, contact >= 85%)."),
):
    """Root-aligned MPJPE, 1 s translation error and contact accuracy against trivial baselines.

    Held-out procedural sequences (seeds never used for training) run through the float reference
    under every device combination, grouped by device count.

    Example: mpx evaluate --checkpoint golden/checkpoints/demo.pt --json
    """
    chosen = tuple(m.strip() for m in modes.split(",") if m.strip())
    bad = [m for m in chosen if m not in ONLINE_MODES + ("offline",)]
    if bad or not chosen:
        raise InputError(None, "--modes", f"expected a subset of stream,compat,offline, got {modes!r}")
    ckpt = resolve_checkpoint(checkpoint)
    result = run_evaluation(ckpt.build_model(), chosen, sequences, seconds, progress=frame_progress)
    result["checkpoint"] = str(ckpt.path)
    result["checkpoint_sha256"] = ckpt.sha256
    if out is not None:
        atomic_write(out, lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"))
    typer.echo(json.dumps(result, indent=2) if as_json else format_table(result))
    if check and not all(g["passes"] for groups in result["modes"].values() for g in groups.values()):
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command()(evaluate)
