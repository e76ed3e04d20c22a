"""What ctm says to a person: results on stdout; errors, warnings and notes on stderr, one line
each however wide (a line per problem is what logs, tails and tests read)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import NoReturn

import typer
from rich.console import Console
from rich.markup import escape

console = Console()
err_console = Console(stderr=True, soft_wrap=True)
COLOURS = {"error": "red", "warning": "yellow"}


def problems(severity: str, lines: Sequence[str]) -> None:
    """`error: …` or `warning: …`, a line each."""
    colour = COLOURS[severity]
    for line in lines:
        err_console.print(f"[{colour}]{severity}:[/{colour}] {escape(line)}", highlight=False)


def error(line: str) -> None:
    problems("error", [line])


def warning(line: str) -> None:
    problems("warning", [line])


def fail(line: str, code: int = 2) -> NoReturn:
    """An error that ends the command with `code` (2: invalid input, the README's exit codes)."""
    error(line)
    raise typer.Exit(code)


def note(source: str, line: str) -> None:
    """A service's or a tool's own line on stderr, prefixed with who says it (plain text: a
    service's stderr is a file the launcher tails)."""
    print(f"{source}: {line}", file=sys.stderr, flush=True)


def done(line: str) -> None:
    """What a command wrote or did, on stderr, so that stdout stays the result."""
    err_console.print(escape(line), highlight=False)
