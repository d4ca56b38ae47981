"""What every generate/ingest command shares: option checks, and running the planned job."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import typer

from vlcdata.core.errors import UserError
from vlcdata.core.frames import ASPECTS
from vlcdata.pipeline.job import DatasetJob, RunFailed, write_dataset


def check_aspect(aspect: str) -> None:
    if aspect not in ASPECTS:
        raise UserError(f"unknown --aspect {aspect!r}; choose {' or '.join(ASPECTS)}")


def run_job(job: DatasetJob) -> dict[str, Any]:
    """Write the dataset, with its card as the last post-step; a failed run (units crashed, too many bad
    items) -> `error: ...`, exit 1. Exit 1, not 2: the input was valid, the data or the machine failed,
    and a rerun resumes.
    """
    from vlcdata.dataset.card import write_card

    try:
        return write_dataset(replace(job, post_steps=(*job.post_steps, write_card)))
    except RunFailed as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
