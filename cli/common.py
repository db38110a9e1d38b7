"""Helpers shared by the command modules: JSON output, errors, console."""

from __future__ import annotations

import json
import sys
from typing import Any, NoReturn

import typer
from rich.console import Console
from rich.text import Text

# Markup off: what we print holds paths, names and messages that may contain brackets
# ("run[red].zarr"), which rich would read as style tags and drop. Style goes through `styled`.
console = Console(markup=False, highlight=False)
err_console = Console(stderr=True, markup=False, highlight=False)


def styled(label: str, style: str, rest: str = "") -> Text:
    """``label`` in ``style``, then ``rest`` as plain text (never read as markup)."""
    return Text.assemble((label, style), rest)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a clear error (no traceback) and exit non-zero.

    The message is plain text, never rich markup (a path like ``run[red].zarr`` must print as
    typed), and it is not wrapped at the terminal width, so what a script or a test reads does not
    depend on the terminal or on how long a path is.
    """
    err_console.print(styled("error:", "bold red", f" {message}"), soft_wrap=True)
    raise typer.Exit(code)


def warn(message: str, label: str = "warning:") -> None:
    """Print a warning (or a note) to stderr: plain text, never wrapped (see :func:`fail`)."""
    err_console.print(styled(label, "bold yellow", f" {message}"), soft_wrap=True)


def print_json(payload: Any) -> None:
    """Write machine-readable output to stdout (nothing else goes there with --json)."""
    sys.stdout.write(json.dumps(payload, indent=2, default=_jsonable) + "\n")


def _jsonable(x: Any) -> Any:
    import numpy as np

    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
