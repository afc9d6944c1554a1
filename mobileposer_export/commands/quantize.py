"""`mpx quantize`: quantize an fp32 step graph, or find the cheapest per-layer plan within a budget."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from reference_runtime.artifacts.config import QUANTIZE_PRECISIONS, write_plan
from reference_runtime.comparator.budgets import budget_section, load_budgets
from reference_runtime.errors import InputError
from reference_runtime.io.files import check_output_path, print_json

from mobileposer_export.defaults import GOLDEN_DIR
from mobileposer_export.progress import frame_progress


def quantize_command(
    source: Path = typer.Argument(..., help="An fp32 artifact: stream_fp32.onnx (ONNX precisions, --auto) or an .mlpackage (coreml-*)."),
    out: Path = typer.Option(..., "--out", help="The quantized artifact, or with --auto the plan JSON."),
    precision: Optional[str] = typer.Option(None, "--precision", help=f"One of {', '.join(QUANTIZE_PRECISIONS)}."),
    plan: Optional[Path] = typer.Option(None, "--plan", help="PLAN.json from --auto, for --precision mixed."),
    auto: bool = typer.Option(False, "--auto", help="Measure per-layer sensitivity and write the cheapest plan within --budget."),
    budget: Path = typer.Option(GOLDEN_DIR / "budgets.toml", "--budget", help="Budget file for --auto."),
    budget_section_name: str = typer.Option("accuracy.mixed", "--budget-section", help="Section of the budget file for --auto."),
    sequences: Optional[List[Path]] = typer.Option(None, "--sequences", help="Calibration .npz files (default: procedural calibration motions)."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary (with --auto: the plan's measurements and timings)."),
):
    """Quantize an exported fp32 step graph, judged in pose space.

    Examples:
      mpx quantize out/stream_fp32.onnx --auto --budget golden/budgets.toml --out plan.json
      mpx quantize out/stream_fp32.onnx --precision mixed --plan plan.json --out out/stream_mixed.onnx
      mpx quantize out/stream_fp32_ios18.mlpackage --precision coreml-p6 --out out/stream_p6_ios18.mlpackage
    """
    from mobileposer_export.quantize.artifact import (check_float_source, check_onnx_source, check_replaceable_package,
                                                      quantize_artifact)
    from mobileposer_export.quantize.calibration import sequences_from

    if not source.exists():
        raise InputError(source, None, "artifact not found")
    check_output_path(out, (source, plan, budget, *(sequences or ())), directory=source.is_dir())
    if source.is_dir() and source.suffix != ".mlpackage":
        raise InputError(source, None, "is a directory; expected an fp32 .onnx step graph or an .mlpackage")
    if not source.is_dir():
        check_onnx_source(source)
    if out.is_symlink():  # a package is replaced whole: never through a link (rmtree refused it, a traceback)
        raise InputError(out, "--out", "is a symlink; name the file or package itself")
    if source.is_dir() and out.exists():
        check_replaceable_package(out)
    if auto:
        from mobileposer_export.quantize.auto_plan import build_auto_plan

        if source.suffix != ".onnx":
            raise InputError(source, None, "--auto works on an fp32 .onnx step graph")
        check_float_source(source, None)
        limits = budget_section(load_budgets(budget), budget_section_name, budget)
        calibration = sequences_from(sequences)
        result, timing = build_auto_plan(source, calibration, limits,
                                         progress=lambda items, label: frame_progress(items, label))
        write_plan(out, result)
        m = result.results["measured"]
        n_int8 = sum(1 for p in result.nodes.values() if p == "int8")
        if as_json:
            print_json({"out": str(out), "int8_layers": n_int8, "layers": len(result.nodes), "measured": m,
                        "network_p50_ms": timing["network_p50_ms"], "chosen": timing["chosen"]})
            return
        typer.echo(f"plan: {n_int8}/{len(result.nodes)} layers int8; mean angle drift {m['mean_angle_deg']:.3f}°, "
                   f"p99 {m['p99_angle_deg']:.3f}°, translation drift {m['tran_drift_cm_per_10s']:.2f} cm/10 s, "
                   f"contact agreement {m['contact_agreement'] * 100:.2f} %; network p50 "
                   f"{timing['network_p50_ms'][timing['chosen']]:.2f} ms (fp32 {timing['network_p50_ms']['0']:.2f} ms, "
                   f"same run), {m['bytes'] / 1e6:.1f} MB (fp32 {m['fp32_bytes'] / 1e6:.1f} MB)")
        typer.echo(f"wrote {out}")
        return
    if precision is None:
        raise InputError(None, "--precision", "give --precision (or --auto)")
    quantize_artifact(source, out, precision, plan_path=plan, sequence_paths=sequences)
    if as_json:
        print_json({"out": str(out), "source": str(source), "precision": precision})
        return
    typer.echo(f"wrote {out} ({precision})")


def register(app: typer.Typer) -> None:
    app.command("quantize")(quantize_command)
