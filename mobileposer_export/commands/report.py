"""`mpx report`: export (or reuse) artifacts, compare and bench them, write one self-contained HTML page."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from reference_runtime.artifacts.config import EXPORT_PRECISIONS

from mobileposer_export.export.pipeline import parse_list


def report_command(
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Checkpoint (release, Lightning or mpx format); default: the bundled demo."),
    out: Path = typer.Option(..., "--out", help="Directory for report.html, report.json and (unless --artifacts) artifacts/."),
    artifacts: Optional[Path] = typer.Option(None, "--artifacts", help="Reuse an export directory (manifest.json) instead of exporting."),
    sequences: Optional[List[Path]] = typer.Option(None, "--sequences", help="IMU .npz files (imu; optional kind, combo, gt_pose_aa, gt_tran). Default: four golden sequences."),
    frames: int = typer.Option(150, "--frames", help="Timed latency frames per configuration, after 30 warm-up frames."),
    sequence_frames: Optional[int] = typer.Option(None, "--sequence-frames", help="Use at most this many frames of each sequence (at least 30: a verdict needs 1 s)."),
    precision: str = typer.Option("fp32,int8", "--precision", help="Precisions to export (fp32 is always needed); the demo also gets its mixed plan."),
    plan: Optional[Path] = typer.Option(None, "--plan", help="Per-node plan for the mixed precision (mpx quantize --auto)."),
    mode: str = typer.Option("stream", "--mode", help="stream or compat."),
    reference: str = typer.Option("torch", "--reference", help="Float reference: torch (eager fp32) or onnx (the fp32 artifact, faster)."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="budgets.toml; default golden/budgets.toml."),
    skeleton: Optional[Path] = typer.Option(None, "--skeleton", help="Skeleton JSON."),
    threads: int = typer.Option(1, "--threads", help="Threads for torch and onnxruntime."),
    lookahead: Optional[str] = typer.Option(None, "--lookahead", help="Comma-separated lookaheads (0-4) of the incremental mode to set against stream: accuracy against ground truth next to latency; default 0,1,2,3,4 in stream mode; none to leave the table out."),
    eval_sequences: int = typer.Option(1, "--eval-sequences", help="Held-out sequences per device count for the lookahead table."),
    eval_seconds: float = typer.Option(8.0, "--eval-seconds", help="Seconds of each held-out sequence for the lookahead table."),
    check: bool = typer.Option(False, "--check", help="Exit 1 unless every artifact but the reference meets its accuracy budget (a precision without a section fails) and no latency budget fails."),
    as_json: bool = typer.Option(False, "--json", help="Print the per-artifact summary as JSON (the full data is OUT/report.json)."),
):
    """Export, compare and benchmark a checkpoint and write OUT/report.html: a summary per artifact
    (size, latency against 16.67 ms, drift in degrees and cm, budget verdicts), per-joint errors,
    error over time by motion kind, latency histograms per stage, a skeleton player (float, quantized,
    ground truth) and the model card. One file, no network.

    Example: mpx report --checkpoint golden/checkpoints/demo.pt --out build/report
    """
    from reference_runtime.constants import ONLINE_MODES
    from reference_runtime.errors import InputError
    from reference_runtime.io.files import check_output_path

    from mobileposer_export.commands.evaluate import _lookaheads
    from mobileposer_export.report import build_report
    from mobileposer_export.report.build import DEFAULT_LOOKAHEADS

    if mode not in ONLINE_MODES:
        raise InputError(None, "--mode", f"expected one of {', '.join(ONLINE_MODES)}, got {mode!r}")
    precisions = parse_list(precision, EXPORT_PRECISIONS, "--precision")
    check_output_path(out, (checkpoint, artifacts, plan, budget, skeleton, *(sequences or ())), directory=True)
    if "fp32" not in precisions:
        precisions.insert(0, "fp32")
    if lookahead is None:
        lookaheads = DEFAULT_LOOKAHEADS if mode == "stream" else ()
    else:
        lookaheads = () if lookahead.strip() == "none" else _lookaheads(lookahead)
    data = build_report(checkpoint, out, artifacts_dir=artifacts, sequence_paths=sequences, frames=frames,
                        sequence_frames=sequence_frames, precisions=tuple(precisions), plan_path=plan, mode=mode,
                        reference=reference, budgets_path=budget, skeleton_path=skeleton, threads=threads,
                        lookaheads=lookaheads, eval_sequences=eval_sequences, eval_seconds=eval_seconds)
    judged = [a for a in data["artifacts"] if not a["is_reference"]]  # the reference is not judged against itself
    failed = not judged or not all(a["passed"] for a in judged)
    if as_json:
        from reference_runtime.io.files import print_json
        print_json({"report": str(data["report_path"]), "passed": not failed, "artifacts": [
            {"name": a["name"], "bytes": a["bytes"], "p99_ms": a["latency"]["total"]["p99_ms"],
             "mean_angle_deg": a["accuracy"]["overall"]["mean_angle_deg"],
             "tran_drift_cm_per_10s": a["accuracy"]["overall"]["tran_drift_cm_per_10s"], "passed": a["passed"]}
            for a in data["artifacts"]]})
        raise typer.Exit(1 if check and failed else 0)
    for a in data["artifacts"]:
        o, lat = a["accuracy"]["overall"], a["latency"]
        typer.echo(f"{a['name']:22} {a['bytes'] / 1e6:6.2f} MB  p99 {lat['total']['p99_ms']:6.2f} ms  "
                   f"{o['mean_angle_deg']:.3f}° mean  {o['tran_drift_cm_per_10s']:.2f} cm/10 s  "
                   f"{'pass' if a['passed'] else 'FAIL'}")
    for r in (data["lookahead"] or {}).get("rows", ()):
        typer.echo(f"{r['config']:22} delay {r['delay_ms']:6.1f} ms (ONNX fp32 p50 {r['onnx_fp32']['p50_ms']:.2f} ms)  "
                   f"MPJPE cm by devices " + " / ".join(f"{a['mpjpe']:.2f}" for _, a in sorted(r["accuracy"].items())))
    typer.echo(f"wrote {data['report_path']} ({data['report_bytes'] / 1e6:.2f} MB) in {data['seconds']['total']:.0f} s")
    raise typer.Exit(1 if check and failed else 0)


def register(app: typer.Typer) -> None:
    app.command("report")(report_command)
