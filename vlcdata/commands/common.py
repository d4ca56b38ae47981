"""What every generate/ingest command does after it has planned its job."""

from __future__ import annotations

from typing import Any

import typer

from vlcdata.executor import DatasetJob, RunFailed, write_dataset


def run_job(job: DatasetJob) -> dict[str, Any]:
    """Write the dataset; a failed run (units crashed, too many bad items) -> `error: ...`, exit 1.

    Exit 1, not 2: the input was valid, the data or the machine failed, and a rerun resumes.
    """
    try:
        return write_dataset(job)
    except RunFailed as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
