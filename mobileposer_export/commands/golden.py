"""`mpx golden generate` / `mpx golden record-budgets` / `mpx golden verify`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from reference_runtime.io.files import print_json

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from mobileposer_export.progress import frame_progress
from mobileposer_export.cli_options import JsonFlag, PickedFormat, PickedMode, PickedPrecision

golden_app = typer.Typer(help="Golden inputs, expected outputs and budgets.", no_args_is_help=True)


@golden_app.command("generate")
def generate_command(
    out: Path = typer.Option(GOLDEN_DIR, "--out", help="Golden directory (sequences/, expected/, MANIFEST.json)."),
    checkpoint: Path = typer.Option(DEMO_CHECKPOINT, "--checkpoint", help="The checkpoint whose float reference outputs are expected."),
):
    """Rebuild the golden sequences and the float reference's expected outputs, deterministically.

    Example: mpx golden generate
    """
    import torch

    from mobileposer_export.validation.golden import generate

    torch.set_num_threads(1)
    manifest = generate(out, checkpoint, progress=lambda work: frame_progress(work, "golden"))
    typer.echo(f"wrote {len(manifest['files'])} golden files and {out / 'MANIFEST.json'}")


@golden_app.command("record-budgets")
def record_budgets_command(
    golden: Path = typer.Option(GOLDEN_DIR, "--golden", help="Golden directory."),
):
    """Record an edited budgets.toml in MANIFEST.json: the generated files must be unchanged (their
    hashes are checked, not rebuilt), and every accuracy section must be one verify can judge by.
    The mixed-precision plan keeps the budget it was searched within (mpx golden generate searches again).

    Example: mpx golden record-budgets
    """
    from mobileposer_export.validation.golden import BUDGETS_NAME, record_budgets

    record_budgets(golden)
    typer.echo(f"recorded {golden / BUDGETS_NAME} in {golden / 'MANIFEST.json'}")


@golden_app.command("verify")
def verify_command(
    target: Path = typer.Argument(..., help="An artifact (.onnx/.ort/.mlpackage) or an export directory (all it lists, or the one --mode/--precision/--format pick)."),
    mode: PickedMode = None,
    precision: PickedPrecision = None,
    fmt: PickedFormat = None,
    golden: Path = typer.Option(GOLDEN_DIR, "--golden", help="Golden directory."),
    sequences: Optional[str] = typer.Option(None, "--sequences", help="Comma-separated golden sequence names (default: all)."),
    physics: bool = typer.Option(False, "--physics/--no-physics", help="Also check fp32 ONNX artifacts with physics on."),
    as_json: JsonFlag = False,
):
    """Check artifacts against the golden outputs and budgets; exit 1 when any budget fails.

    Examples:
      mpx golden verify out/ --json
      mpx golden verify out/ --mode stream --precision int8 --format onnx
    """
    import torch

    from mobileposer_export.validation.golden import artifacts_in, check_manifest, verify_artifact

    torch.set_num_threads(1)
    manifest = check_manifest(golden)
    names = [s.strip() for s in sequences.split(",")] if sequences else None
    reports = []
    if mode is None and precision is None and fmt is None:
        paths = artifacts_in(target)
    else:
        from reference_runtime.artifacts.card import ARTIFACT_FORMATS, resolve_artifact
        paths = [resolve_artifact(target, mode, precision, fmt, tuple(ARTIFACT_FORMATS)).path]
    for path in frame_progress(paths, "verify"):
        reports.append(verify_artifact(path, golden, names, manifest=manifest, mode=mode))
        if physics and reports[-1]["backend"] == "onnx" and reports[-1]["precision"] == "fp32" and reports[-1]["mode"] == "stream":
            reports.append(verify_artifact(path, golden, names, physics=True, manifest=manifest, mode=mode))
    passed = all(r["passed"] for r in reports)
    if as_json:
        print_json({"passed": passed, "reports": reports})
    else:
        console = Console(width=max(Console().width, 120))
        table = Table("artifact", "budget section", "metric", "limit", "measured", "result",
                      title=f"golden verify ({golden})")
        for r in reports:
            label = Path(r["artifact"]).name + (" +physics" if r["physics"] else "")
            section = r["budget_section"]
            for c in r["checks"]:
                measured = "—" if c["measured"] is None else f"{c['measured']:.4g}"
                table.add_row(label, section, c["metric"], f"{c['kind']} {c['limit']:g}", measured,
                              "[green]pass[/]" if c["passed"] else "[red]FAIL[/]")
                label = section = ""
        console.print(table)
        console.print("[green]all budgets met[/]" if passed else "[red]budget failures[/]")
    raise typer.Exit(0 if passed else 1)


def register(app: typer.Typer) -> None:
    app.add_typer(golden_app, name="golden")
