"""`mpx`: the command-line tool. Each module in mobileposer_export/commands adds its commands."""

from __future__ import annotations

import importlib
import pkgutil
import sys

import typer

from reference_runtime.errors import InputError, one_line_warnings
from reference_runtime.io.interrupts import INTERRUPTS, exit_code, sigterm_raises

from mobileposer_export import commands

app = typer.Typer(
    name="mpx",
    help=(
        "MobilePoser export toolkit: replay, export, quantize, compare and benchmark pose-from-IMU models.\n\n"
        "Common workflows (the bundled demo checkpoint is the default):\n\n"
        "  mpx demo: the demo model on a built-in walk, all modes\n\n"
        "  mpx replay IN.npz --checkpoint CKPT --out OUT.npz: float reference outputs\n\n"
        "  mpx export --out DIR --precision fp32,int8: ONNX (+ .ort) and Core ML step graphs\n\n"
        "  mpx quantize DIR/stream_fp32.onnx --auto --out plan.json: cheapest plan within budget\n\n"
        "  mpx compare DIR/stream_fp32.onnx DIR/stream_int8.onnx: drift in degrees and cm\n\n"
        "  mpx golden verify DIR: artifacts against the golden outputs\n\n"
        "  mpx bench --json bench.json: 60 Hz latency benchmark\n\n"
        "  mpx report --out build/report: one self-contained HTML report\n\n"
        "Exit codes: 0 ok, 1 budget or comparison failure, 2 bad input."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)



@app.callback()
def _root() -> None:
    """MobilePoser export toolkit."""


for _info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
    importlib.import_module(f"{commands.__name__}.{_info.name}").register(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point: bad input becomes one clear line on stderr and exit code 2, never a traceback."""
    one_line_warnings()
    try:
        with sigterm_raises():
            code = app(args=argv, standalone_mode=False)  # a typer.Exit comes back as its exit code here
    except InputError as exc:
        typer.secho(f"error: {exc}", err=True, fg="red")
        sys.exit(2)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        typer.secho("aborted", err=True)
        sys.exit(130)
    except INTERRUPTS as exc:  # SIGTERM (typer itself turns Ctrl-C into exit code 130); cleanup has run
        typer.secho("terminated" if exit_code(exc) == 143 else "aborted", err=True)
        sys.exit(exit_code(exc))
    except Exception as exc:  # click usage errors carry their own exit code
        try:
            from click import ClickException
        except ImportError:  # typer >= 0.29 vendors click instead of depending on it
            from typer._click.exceptions import ClickException
        if isinstance(exc, ClickException):
            exc.show()
            sys.exit(2 if exc.exit_code == 2 else exc.exit_code)
        raise
    sys.exit(code if isinstance(code, int) else 0)
