"""User-facing errors: one line on stderr, exit code 2, never a traceback."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer

F = TypeVar("F", bound=Callable[..., Any])


class UserError(Exception):
    """A mistake in the user's input (bad argument, missing file, wrong directory).

    Raised anywhere below a CLI command; the command wrapper turns it into a one-line message
    and exit code 2. Bad *data inside* a dataset is not a UserError: it is skipped and reported.
    """


class DataError(Exception):
    """A bad item inside a dataset (corrupt record, undecodable image): skipped and listed."""


def cli_errors(fn: F) -> F:
    """Wrap a Typer command so UserError becomes `error: ...` + exit 2 (no traceback), and a DataError that
    reaches the command (bad data where a command needs it whole, e.g. a frame the card must show) exit 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(2) from None
        except DataError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]
