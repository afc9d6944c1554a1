"""`mpx evaluate`: accuracy of a checkpoint on held-out procedural sequences, per device count."""

from __future__ import annotations

from pathlib import Path

import typer

from typing import Optional

from reference_runtime.constants import DEFAULT_LOOKAHEAD, INCREMENTAL, LOOKAHEADS, REFERENCE_MODES
from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, check_output_path, json_text, print_json

from mobileposer_export.defaults import resolve_checkpoint
from mobileposer_export.validation.evaluation import KIND_SETS, evaluate as run_evaluation
from mobileposer_export.progress import frame_progress
from mobileposer_export.cli_options import JsonFlag


def format_table(result: dict) -> str:
    header = (f"{'mode':14} {'devices':>7} {'MPJPE cm':>9} {'standing':>9} {'ratio':>6} {'1s tran cm':>11} "
              f"{'zero-vel':>9} {'ratio':>6} {'contact %':>10} {'pass':>5}")
    lines = [header, "-" * len(header)]
    for mode, groups in result["modes"].items():
        for n, g in groups.items():
            lines.append(f"{mode:14} {n:>7} {g['mpjpe']:9.2f} {g['mpjpe_baseline']:9.2f} {g['mpjpe_ratio']:6.2f} "
                         f"{g['tran']:11.2f} {g['tran_baseline']:9.2f} {g['tran_ratio']:6.2f} {g['contact']:10.1f} "
                         f"{'yes' if g['passes'] else 'NO':>5}")
    if result.get("latency"):
        header = (f"{'mode':14} {'lookahead':>9} {'+ ms':>7} {'compute ms':>11} {'latency ms':>11} "
                  f"{'M mult-add':>11}")
        lines += ["", "latency: lookahead at 30 fps + eager float compute per frame (one thread, CPU time)", header,
                  "-" * len(header)]
        for mode, t in result["latency"].items():
            lines.append(f"{mode:14} {t['lookahead']:9d} {t['lookahead_ms']:7.1f} {t['compute_ms']:11.2f} "
                         f"{t['total_ms']:11.1f} {t['multiply_adds'] / 1e6:11.1f}")
    return "\n".join(lines)


def evaluate(
    checkpoint: Path = typer.Option(None, help="Checkpoint (default: the bundled demo checkpoint)."),
    modes: str = typer.Option("stream,compat", help="Comma-separated modes of the float reference: stream, compat, "
                                                    "offline, incremental."),
    lookahead: Optional[str] = typer.Option(None, "--lookahead", help="incremental only: comma-separated lookaheads "
                                                                      "(frames, 0-4; default 4), one row each."),
    sequences: int = typer.Option(8, min=1, help="Held-out sequences per device-count group."),
    seconds: float = typer.Option(15.0, min=3.0, help="Length of each held-out sequence (s)."),
    kinds: str = typer.Option("procedural", help="Held-out motion set: procedural (the trained kinds, unseen "
                                                 "seeds) or novel (locomotion kinds no training set has)."),
    as_json: JsonFlag = False,
    out: Path = typer.Option(None, help="Also write the JSON result to this file."),
    check: bool = typer.Option(False, help="Exit 1 unless every group meets the targets "
                                           "(MPJPE and 1 s translation <= 50% of baseline, contact >= 85%)."),
):
    """Root-aligned MPJPE, 1 s translation error and contact accuracy against trivial baselines.

    Held-out procedural sequences (seeds never used for training) run through the float reference
    under every device combination, grouped by device count.

    Examples:
      mpx evaluate --checkpoint golden/checkpoints/demo.pt --json
      mpx evaluate --modes stream,incremental --lookahead 0,1,2,3,4
    """
    chosen = tuple(m.strip() for m in modes.split(",") if m.strip())
    bad = [m for m in chosen if m not in REFERENCE_MODES]
    if bad or not chosen:
        raise InputError(None, "--modes", f"expected a subset of {','.join(REFERENCE_MODES)}, got {modes!r}")
    lookaheads = _lookaheads(lookahead)
    if lookahead is not None and INCREMENTAL not in chosen:
        raise InputError(None, "--lookahead", "applies to --modes incremental only (the other modes look 4 frames ahead)")
    if kinds not in KIND_SETS:
        raise InputError(None, "--kinds", f"expected one of {', '.join(KIND_SETS)}, got {kinds!r}")
    ckpt = resolve_checkpoint(checkpoint)
    if out is not None:  # before the work, and never over the checkpoint it reads (--out ck.pt made it JSON)
        check_output_path(out, (ckpt.path,))
    result = run_evaluation(ckpt.build_model(), chosen, sequences, seconds, progress=frame_progress,
                            lookaheads=lookaheads, kinds=kinds)
    result["checkpoint"] = str(ckpt.path)
    result["checkpoint_sha256"] = ckpt.sha256
    if out is not None:
        atomic_write(out, lambda tmp: tmp.write_text(json_text(result)))
    if as_json:
        print_json(result)
    else:
        typer.echo(format_table(result))
    if check and not all(g["passes"] for groups in result["modes"].values() for g in groups.values()):
        raise typer.Exit(1)


def _lookaheads(text: str | None) -> tuple[int, ...]:
    if text is None:
        return (DEFAULT_LOOKAHEAD,)
    items = [t.strip() for t in text.split(",") if t.strip()]
    allowed = {str(v): v for v in LOOKAHEADS}
    if not items or any(t not in allowed for t in items) or len(set(items)) != len(items):
        raise InputError(None, "--lookahead", f"expected distinct values among {','.join(allowed)}, got {text!r}")
    return tuple(allowed[t] for t in items)


def register(app: typer.Typer) -> None:
    app.command()(evaluate)
