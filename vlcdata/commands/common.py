"""What every generate/ingest command shares: option checks, and running the planned job."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import typer

from vlcdata.core.errors import UserError
from vlcdata.core.frames import ASPECTS

if TYPE_CHECKING:
    from vlcdata.pipeline.job import DatasetJob

BOUND_HELP = ("Change a bound on untrusted input, NAME=VALUE (repeatable; 64M, 1G, 2e9 accepted), e.g. "
              "--bound tar_member_bytes=1G. Names: pickle_bytes, pickle_array_bytes, pickle_nodes, pickle_depth, "
              "item_seconds, tar_member_bytes, image_pixels, json_bytes, json_depth, json_number_digits "
              "(defaults: docs/design.md).")


def bound_option() -> Any:
    return typer.Option(None, "--bound", help=BOUND_HELP)


def check_aspect(aspect: str) -> None:
    if aspect not in ASPECTS:
        raise UserError(f"unknown --aspect {aspect!r}; choose {' or '.join(ASPECTS)}")


def run_job(job: DatasetJob) -> dict[str, Any]:
    """Write the dataset, with its card as the last post-step; a failed run (units crashed, too many bad
    items) -> `error: ...`, exit 1. Exit 1, not 2: the input was valid, the data or the machine failed,
    and a rerun resumes.
    """
    from vlcdata.dataset.card import write_card
    from vlcdata.pipeline.job import RunFailed, write_dataset

    try:
        return write_dataset(replace(job, post_steps=(*job.post_steps, write_card)))
    except RunFailed as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
