"""Options that several commands share, declared once so that each means the same everywhere."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

# picking one artifact of an export directory (reference_runtime.artifacts.card.resolve_artifact)
PickedMode = Annotated[Optional[str], typer.Option(
    "--mode", help="Which mode's artifact of an export directory (default stream); checked against a file's card.")]
PickedPrecision = Annotated[Optional[str], typer.Option(
    "--precision", help="Which precision of an export directory (default fp32); checked against a listed file's manifest.")]
PickedFormat = Annotated[Optional[str], typer.Option(
    "--format", help="Which form of an export directory: onnx, ort or coreml (default .onnx, else .ort, else .mlpackage).")]
# every reporting command prints through reference_runtime.io.files.print_json
JsonFlag = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
