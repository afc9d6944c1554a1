"""`mpx compare A B`: pose-space differences of B against A, optionally checked against budgets."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.table import Table

from reference_runtime.comparator.budgets import load_budgets
from reference_runtime.io.files import print_json

from mobileposer_export.validation.compare import compare, default_sequences
from mobileposer_export.progress import frame_progress
from mobileposer_export.cli_options import JsonFlag


def compare_command(
    # help texts are rich markup: the backslash keeps "[/FORMAT]" from reading as a closing tag
    a: str = typer.Argument(..., help="Reference: torch:CKPT, an artifact (.onnx/.ort/.mlpackage), an export DIR (its --mode fp32 graph), DIR#PRECISION\\[/FORMAT] or DIR/manifest.json#ENTRY."),
    b: str = typer.Argument(..., help="Candidate, same forms as A."),
    sequences: Optional[List[Path]] = typer.Option(None, "--sequences", help="IMU .npz files (key imu; optional kind, combo). Default: golden/sequences."),
    mode: Optional[str] = typer.Option(None, "--mode", help="stream or compat; default: the artifact's own mode."),
    skeleton: Optional[Path] = typer.Option(None, "--skeleton", help="Skeleton JSON for torch:CKPT specs."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="budgets.toml; exit 1 when a budget is exceeded."),
    budget_section_name: Optional[str] = typer.Option(None, "--budget-section", help="Section of the budget file (default accuracy.<B's precision>)."),
    as_json: JsonFlag = False,
):
    """Compare B against A over IMU sequences: tensor errors, joint-angle and position differences per
    joint, translation drift, contact agreement, jitter change; per device combination and motion kind.

    Examples:
      mpx compare out/stream_fp32.onnx out/stream_int8.onnx --budget golden/budgets.toml
      mpx compare out out#int8/ort --mode compat --json
    """
    paths = list(sequences) if sequences else default_sequences()
    budgets = load_budgets(budget) if budget is not None else None  # a bad file is refused before the work
    report = compare(a, b, paths, mode=mode, skeleton_path=skeleton,
                     progress=lambda seqs: frame_progress(seqs, "comparing"),
                     budgets=budgets, section=budget_section_name, budgets_path=budget)
    failed = not report["passed"]
    if as_json:
        print_json(report)
    else:
        _print(report)
    raise typer.Exit(1 if failed else 0)


def _print(report: dict) -> None:
    console = Console()
    o = report["overall"]
    console.print(f"[bold]{report['b']}[/] against [bold]{report['a']}[/] — mode {report['mode']}, "
                  f"{len(report['sequences'])} sequences, {o['frames']} frames")
    tensors = Table("output", "max abs", "mean abs", "cosine", title="tensor errors")
    for key, e in report["tensor"].items():
        tensors.add_row(key, f"{e['max_abs']:.3g}", f"{e['mean_abs']:.3g}", f"{e['cosine']:.6f}")
    console.print(tensors)
    pose = Table("group", "mean °", "p99 °", "MPJPE diff cm", "tran drift cm/10s", "contact agree", "jitter Δ %",
                 title="pose-space differences")

    def row(name, s):
        pose.add_row(name, f"{s['mean_angle_deg']:.3f}", f"{s['p99_angle_deg']:.3f}", f"{s['mpjpe_diff_cm']:.3f}",
                     f"{s['tran_drift_cm_per_10s']:.3f}", f"{s['contact_agreement'] * 100:.2f} %",
                     f"{s['jitter_change_pct']:+.1f}")
    row("all", o)
    for group in ("by_combo", "by_kind"):
        for name, s in report[group].items():
            row(f"{group[3:]}: {name}", s)
    console.print(pose)
    joints = sorted(o["per_joint"].items(), key=lambda kv: -kv[1]["mean_angle_deg"])[:6]
    console.print("largest per-joint angle differences: " +
                  ", ".join(f"{name} {v['mean_angle_deg']:.3f}° (p99 {v['p99_angle_deg']:.3f}°)" for name, v in joints))
    console.print("worst frames: " + "; ".join(f"{w['label']} {w['mean_angle_deg']:.3f}° (max at {w['max_joint']})"
                                               for w in o["worst_frames"]))
    if "budget" in report:
        table = Table("budget", "limit", "measured", "result", title=f"budget {report['budget']['section']}")
        for c in report["budget"]["checks"]:
            measured = "—" if c["measured"] is None else f"{c['measured']:.4g}"
            table.add_row(c["metric"], f"{c['kind']} {c['limit']:g}", measured,
                          "[green]pass[/]" if c["passed"] else "[red]FAIL[/]")
        console.print(table)


def register(app: typer.Typer) -> None:
    app.command("compare")(compare_command)
