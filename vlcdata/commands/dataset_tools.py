"""`vlcdata validate`, `vlcdata card`, `vlcdata stats`: commands on a finished dataset directory."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from vlcdata.commands.common import bound_option
from vlcdata.core.errors import cli_errors


@cli_errors
def validate(
    directory: Path = typer.Argument(..., help="Dataset directory (holds manifest.json)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    bound: list[str] = bound_option(),
) -> None:
    """Re-read every shard, strictly: checksums, sizes, episode counts, every episode's metadata against the
    Episode record, frame counts and sizes against the manifest, that every frame decodes, and that no file
    the manifest does not list sits beside the shards.

    Exit 1 with a one-line reason per problem on any mismatch.

    Examples:

      vlcdata validate data/mw50
    """
    from vlcdata.core.limits import parse_limits
    from vlcdata.dataset.validate import validate_dataset

    problems = validate_dataset(directory, quiet=quiet, limits=parse_limits(bound))
    if problems:
        for p in problems:
            typer.echo(f"invalid: {p}", err=True)
        raise typer.Exit(1)
    typer.echo(f"ok: {directory} matches its manifest")


@cli_errors
def card(directory: Path = typer.Argument(..., help="Dataset directory (holds manifest.json).")) -> None:
    """(Re)write the dataset card DIR/README.md and its contact sheet from the manifest.

    Examples:

      vlcdata card data/mw50
    """
    from vlcdata.dataset.card import write_card
    from vlcdata.dataset.manifest import read_manifest

    path = write_card(directory, read_manifest(directory))
    typer.echo(f"wrote {path}")


@cli_errors
def stats(
    directory: Path = typer.Argument(..., help="Dataset directory (holds manifest.json)."),
    as_json: bool = typer.Option(False, "--json", help="Print the totals as JSON."),
) -> None:
    """Print a dataset's summary: episodes, successes, failures and frames per split and task.

    Examples:

      vlcdata stats data/mw50
      vlcdata stats data/mw50 --json
    """
    from vlcdata.dataset.manifest import read_manifest
    from vlcdata.dataset.summary import summary_text

    manifest = read_manifest(directory)
    if as_json:
        typer.echo(json.dumps({k: manifest[k] for k in ("totals", "by_split", "by_task", "by_dataset")}, indent=2))
    else:
        typer.echo(summary_text(manifest))


def register(app: typer.Typer) -> None:
    app.command("validate")(validate)
    app.command("card")(card)
    app.command("stats")(stats)
