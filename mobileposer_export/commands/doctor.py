"""`mpx doctor`: what this machine has, and what would fail or be skipped because of it."""

from __future__ import annotations

import importlib.util
import platform
import shutil
import sys
from importlib import metadata

import typer

from reference_runtime.io.files import print_json
from reference_runtime.machine import cpu_info

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, REPO_ROOT

# (import name, distribution, needed for); every one of these is a dependency in pyproject.toml
REQUIRED = (("torch", "torch", "everything on the torch side"), ("numpy", "numpy", "everything"),
            ("onnx", "onnx", "ONNX export"), ("onnxruntime", "onnxruntime", "the runtime, compare, bench"),
            ("coremltools", "coremltools", "Core ML export"), ("osqp", "osqp", "physics refinement"),
            ("scipy", "scipy", "physics QP matrices"), ("onnxconverter_common", "onnxconverter-common", "ONNX fp16"),
            ("onnxscript", "onnxscript", "ONNX export (dynamo)"),
            ("threadpoolctl", "threadpoolctl", "Core ML interpreter threads"), ("typer", "typer", "the CLI"),
            ("rich", "rich", "the CLI"))
OPTIONAL = (("pytest", "pytest", "make test"), ("hypothesis", "hypothesis", "property tests"))
PINNED_TORCH = "2.13.0"
SHARED_FIXTURE = REPO_ROOT.parent / "shared" / "fixtures" / "release_layout"
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def _package(module: str, dist: str, purpose: str) -> dict:
    try:
        version = metadata.version(dist)
    except metadata.PackageNotFoundError:
        version = None
    present = importlib.util.find_spec(module) is not None
    return {"module": module, "distribution": dist, "version": version if present else None, "present": present,
            "needed_for": purpose}


def diagnose() -> dict:
    required = [_package(*p) for p in REQUIRED]
    optional = [_package(*p) for p in OPTIONAL]
    problems, notes = [], []
    for p in required:
        if not p["present"]:
            problems.append(f"{p['distribution']} is not installed ({p['needed_for']} fails); run `make setup`")
    torch_version = next(p["version"] for p in required if p["module"] == "torch")
    if torch_version and torch_version.split("+")[0] != PINNED_TORCH:
        notes.append(f"torch {torch_version} is not the pinned {PINNED_TORCH}: export parity is tested on {PINNED_TORCH}")
    for p in optional:
        if not p["present"]:
            notes.append(f"{p['distribution']} is missing: `make test` needs it (pip install -e '.[dev]')")
    providers = None
    if any(p["module"] == "onnxruntime" and p["present"] for p in required):
        import onnxruntime
        providers = onnxruntime.get_available_providers()
    coreml = ("native: Core ML runs the .mlpackage (macOS)" if sys.platform == "darwin" else
              "interpreted: Core ML prediction needs macOS; here the ML Program runs in the bundled numpy interpreter (slow)")
    chromium = next((shutil.which(n) for n in CHROMIUM_NAMES if shutil.which(n)), None)
    if chromium is None:
        notes.append("no chromium: the browser checks of `mpx report` (tests/test_report.py) skip; apt-get install -y chromium")
    if not SHARED_FIXTURE.is_dir():
        notes.append(f"the release-layout fixture {SHARED_FIXTURE} is absent: tests that need it skip")
    for path, what in ((DEMO_CHECKPOINT, "the bundled demo checkpoint"), (GOLDEN_DIR / "budgets.toml", "the budgets"),
                       (GOLDEN_DIR / "MANIFEST.json", "the golden manifest")):
        if not path.is_file():
            problems.append(f"{what} ({path}) is missing: commands that default to it fail")
    return {"python": platform.python_version(), "platform": platform.platform(), "required": required,
            "optional": optional, "cpu": cpu_info(), "onnxruntime_providers": providers, "coreml_prediction": coreml,
            "chromium": chromium, "shared_fixture": str(SHARED_FIXTURE) if SHARED_FIXTURE.is_dir() else None,
            "problems": problems, "notes": notes, "ok": not problems}


def doctor(as_json: bool = typer.Option(False, "--json", help="Print the diagnosis as one JSON object.")):
    """Versions of the packages this project needs, CPU features (AVX2, AVX-512, VNNI), whether Core ML
    runs natively, and what would fail or skip here. Exit 0, or 1 when something required is missing.

    Example: mpx doctor --json
    """
    report = diagnose()
    if as_json:
        print_json(report)
    else:
        lines = [f"python {report['python']} on {report['platform']}"]
        for p in report["required"] + report["optional"]:
            lines.append(f"  {p['distribution']:22} {p['version'] or 'MISSING':14} {p['needed_for']}")
        cpu = report["cpu"]
        present = [k for k, v in cpu["flags"].items() if v]
        lines.append(f"cpu: {cpu['model']} ({cpu['machine']}); features: {', '.join(present) or 'none of interest'}")
        lines.append(f"onnxruntime providers: {', '.join(report['onnxruntime_providers'] or ['-'])}")
        lines.append(f"Core ML prediction: {report['coreml_prediction']}")
        lines.append(f"chromium: {report['chromium'] or 'absent'}")
        lines += [f"problem: {p}" for p in report["problems"]] + [f"note: {n}" for n in report["notes"]]
        lines.append("ok" if report["ok"] else "something required is missing")
        typer.echo("\n".join(lines))
    raise typer.Exit(0 if report["ok"] else 1)


def register(app: typer.Typer) -> None:
    app.command("doctor")(doctor)
