"""What every generate/ingest command shares: the job's settings (`JobSettings`), and running the job."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from vlcdata.core.errors import UserError
from vlcdata.core.options import from_values, option
from vlcdata.formats import FORMATS, check_format
from vlcdata.pipeline.engines import ENGINES

if TYPE_CHECKING:
    from vlcdata.pipeline.job import DatasetJob

BOUND_HELP = ("Change a bound on untrusted input, NAME=VALUE (repeatable; 64M, 1G, 2e9 accepted), e.g. "
              "--bound tar_member_bytes=1G. Names: pickle_bytes, pickle_array_bytes, pickle_nodes, pickle_depth, "
              "item_seconds, tar_member_bytes, image_pixels, json_bytes, json_depth, json_number_digits "
              "(defaults: docs/design.md).")


def bound_option() -> Any:
    return typer.Option(None, "--bound", help=BOUND_HELP)


# One default for every command: a unit is one process decoding or rendering, so all CPUs; pass --workers
# lower where a worker is large (TensorFlow for openx). Not in the fingerprint: a run resumes with any value.
DEFAULT_WORKERS = os.cpu_count() or 1
# One default for every ingest command: the loosest of the old ones (0.25; vlmbench had 0.05), so no run that
# passed before fails now. Not in the fingerprint either. Generation keeps 1 (GenerationJobSettings).
DEFAULT_MAX_BAD = 0.25


@dataclass(kw_only=True)
class JobSettings:
    """How any generate/ingest job writes and runs: only `format` is part of the dataset's identity."""

    format: str = option("webdataset", f"Output format: {' or '.join(FORMATS)}.")  # check_format checks it
    workers: int = option(DEFAULT_WORKERS, "Worker processes (0: run inline).", min=0, identity=False,
                          command=False)
    engine: str = option("local", "local (process pool) or ray (the same units on Ray; needs the ray extra).",
                         choices=ENGINES, identity=False, command=False)
    ray_address: str | None = option(None, "Ray cluster address with --engine ray (e.g. auto); default: a local "
                                     "Ray.", identity=False, command=False)
    max_bad: float = option(DEFAULT_MAX_BAD, "Fail the run when more than this fraction of items (episodes, "
                            "generation slots) is bad or skipped.", min=0.0, max=1.0, identity=False, command=False)
    overwrite: bool = option(False, "Replace an existing different dataset at --out (only a directory a vlcdata "
                             "run wrote).", identity=False, command=False)
    bound: list[str] = option(None, BOUND_HELP, identity=False, command=False)
    quiet: bool = option(False, "No progress bar or summary.", short="-q", identity=False, command=False)

    def checks(self) -> None:
        if self.engine == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise UserError("--engine ray needs Ray: pip install '.[ray]'") from None


@dataclass(kw_only=True)
class GenerationJobSettings(JobSettings):
    """A generator's job: a slot it could not fill (no run with the wanted outcome in --max-draws seeds) is
    not bad input but a shortfall, warned about per task; by default it never fails the run, as before."""

    max_bad: float = option(1.0, "Fail the run when more than this fraction of episode slots could not be "
                            "generated (default 1: never; each shortfall is warned about).", min=0.0, max=1.0,
                            identity=False, command=False)


def job_settings(values: dict[str, Any], resolution: int, cls: type[JobSettings] = JobSettings) -> JobSettings:
    """The command's JobSettings, checked (with what the format needs of --resolution)."""
    from vlcdata.core.limits import parse_limits

    job = from_values(cls, values)
    check_format(job.format, resolution)
    parse_limits(job.bound)  # a bad --bound is refused before any work
    return job


def job_options(job: JobSettings) -> dict[str, Any]:
    """DatasetJob's keywords for how the job runs."""
    from vlcdata.core.limits import parse_limits

    return {"storage": job.format, "workers": job.workers, "engine": job.engine, "ray_address": job.ray_address,
            "max_bad": job.max_bad, "overwrite": job.overwrite, "quiet": job.quiet, "limits": parse_limits(job.bound)}


def finish(out: Path, manifest: dict[str, Any], quiet: bool) -> None:
    from vlcdata.dataset.summary import summary_text

    if not quiet:
        typer.echo(summary_text(manifest))
    typer.echo(f"wrote {out}")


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
