"""Errors for bad input: each names the file, the field and what was expected."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input. The CLI turns it into one line on stderr and exit code 2."""

    def __init__(self, file, field: str | None, problem: str):
        self.file = str(file) if file is not None else None
        self.field = field
        self.problem = problem
        where = self.file or "<input>"
        if field:
            where += f": field '{field}'"
        super().__init__(f"{where}: {problem}")


def one_line_warnings() -> None:
    """Warnings on the command line as one line each ("warning: ..."), not Python's two-line form."""
    import warnings

    warnings.formatwarning = lambda message, category, filename, lineno, line=None: f"warning: {message}\n"
