"""The package's dependency direction, read from the import statements of every module."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI_PARTS = ("mobileposer_export/cli.py", "mobileposer_export/commands/")


def imported_modules(path: Path) -> set[str]:
    """Every module an import statement of `path` names (relative imports resolved against its package)."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def test_only_the_cli_imports_commands():
    offenders = []
    for path in sorted(ROOT.glob("mobileposer_export/**/*.py")) + sorted(ROOT.glob("reference_runtime/**/*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(CLI_PARTS):
            continue
        bad = sorted(m for m in imported_modules(path)
                     if m == "mobileposer_export.commands" or m.startswith("mobileposer_export.commands."))
        if bad:
            offenders.append(f"{rel}: {', '.join(bad)}")
    assert not offenders, "library modules import the CLI: " + "; ".join(offenders)


# what the torch-free runtime may import beyond the standard library and itself
RUNTIME_THIRD_PARTY = {"numpy", "onnxruntime", "osqp", "scipy", "threadpoolctl", "tomli", "coremltools"}


def test_the_runtime_imports_neither_the_torch_side_nor_torch():
    """Dependencies point one way: mobileposer_export may use reference_runtime, never the reverse;
    coremltools only for native Core ML on macOS (the interpreter decodes the package itself)."""
    import sys

    offenders = []
    for path in sorted(ROOT.glob("reference_runtime/**/*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for module in imported_modules(path):
            top = module.split(".")[0]
            if top in ("reference_runtime", "__future__") or top in sys.stdlib_module_names:
                continue
            if top not in RUNTIME_THIRD_PARTY:
                offenders.append(f"{rel}: {module}")
            elif top == "coremltools" and rel != "reference_runtime/backends/coreml.py":
                offenders.append(f"{rel}: {module} (only the macOS path of backends/coreml.py may)")
    assert not offenders, "the runtime imports outside its dependencies: " + "; ".join(offenders)
