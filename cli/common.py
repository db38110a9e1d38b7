"""Helpers shared by the command modules: JSON output, errors, console."""

from __future__ import annotations

import json
import sys
from typing import Any, NoReturn

import typer
from rich.console import Console
from rich.text import Text

console = Console()
err_console = Console(stderr=True)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a clear error (no traceback) and exit non-zero.

    The message is plain text, never rich markup (a path like ``run[red].zarr`` must print as
    typed), and it is not wrapped at the terminal width, so what a script or a test reads does not
    depend on the terminal or on how long a path is.
    """
    err_console.print(Text.assemble(("error:", "bold red"), " ", message), soft_wrap=True)
    raise typer.Exit(code)


def warn(message: str) -> None:
    """Print a warning to stderr: plain text, never wrapped (see :func:`fail`)."""
    err_console.print(Text.assemble(("warning:", "bold yellow"), " ", message), soft_wrap=True)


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
