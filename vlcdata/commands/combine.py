"""`vlcdata merge`, `vlcdata split`: new datasets from stored WebDataset ones, frames copied as stored."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer

from vlcdata.core.errors import UserError, cli_errors


def _run(directories: list[Path], out: Path, val_fraction: float, overwrite: bool, quiet: bool) -> None:
    from vlcdata.commands.common import run_job
    from vlcdata.dataset.combine import CopySource, plan_copy
    from vlcdata.pipeline.job import DatasetJob

    units, extra = plan_copy(directories, val_fraction)
    manifest = run_job(DatasetJob(
        out_dir=out, source=CopySource(), units=units, command=shlex.join(["vlcdata", *sys.argv[1:]]),
        storage="webdataset", workers=0, overwrite=overwrite, quiet=quiet, desc="shards",
        inputs=tuple((f"DIR {d}", d) for d in directories), **extra))
    t = manifest["totals"]
    typer.echo(f"wrote {out}: {t['episodes']} episodes ("
               + ", ".join(f"{s} {c['episodes']}" for s, c in manifest["by_split"].items()) + ")")


@cli_errors
def merge(
    directories: list[Path] = typer.Argument(..., help="Two or more WebDataset dataset directories."),
    out: Path = typer.Option(..., "--out", help="The merged dataset's directory."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier vlcdata output in --out."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Merge datasets into one: every episode keeps its split and key, every frame its stored JPEG bytes.
    Refuses inputs whose frame counts or resolutions differ, or that share an episode key.

    Examples:

      vlcdata merge data/mw50 data/toy --out data/mw50-toy
    """
    if len(directories) < 2:
        raise UserError("merge needs two or more dataset directories")
    _run(directories, out, 0.0, overwrite, quiet)


@cli_errors
def split(
    directory: Path = typer.Argument(..., help="A WebDataset dataset directory."),
    val_fraction: float = typer.Option(..., "--val-fraction", min=0.0, max=1.0,
                                       help="Fraction of the train episodes moved to val, chosen by key hash."),
    out: Path = typer.Option(..., "--out", help="The new dataset's directory."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier vlcdata output in --out."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Copy a dataset with a deterministic fraction of its train episodes moved to val (by key hash: the rule
    of `ingest --val-fraction`); val and test episodes stay, keys and frames are copied as stored.

    Examples:

      vlcdata split data/mw50 --val-fraction 0.1 --out data/mw50-split
    """
    if val_fraction <= 0:
        raise UserError("--val-fraction must be above 0 (0 would copy the dataset unchanged)")
    _run([directory], out, val_fraction, overwrite, quiet)


def register(app: typer.Typer) -> None:
    app.command("merge")(merge)
    app.command("split")(split)
