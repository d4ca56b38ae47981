"""`vlcdata generate metaworld`: successes from scripted experts, failures from noisy experts."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from vlcdata.commands.common import GenerationJobSettings
from vlcdata.core.errors import cli_errors
from vlcdata.core.options import data_command, from_values
from vlcdata.sources.settings import MetaWorldSettings


@cli_errors
@data_command(MetaWorldSettings, GenerationJobSettings)
def generate(out: Path = typer.Option(..., "--out", help="Output dataset directory."), **values: Any) -> None:
    """Generate Meta-World videos: expert successes (captioned) and noisy-expert failures (no caption).

    Each episode starts from a seeded initial configuration; only the K stored frames are rendered.
    Rerunning an interrupted command resumes it; the same arguments give byte-identical shards.

    Examples:

      vlcdata generate metaworld --tasks all --successes 40 --failures 32 --noise 0.7 --out data/mw50

      vlcdata generate metaworld --split mw40 --successes 40 --failures 32 --out data/mw40

      vlcdata generate metaworld --split mw10 --split-name test --out data/mw10

      vlcdata generate metaworld --tasks reach-v3 --successes 4 --failures 4 --format lerobot --out data/mw-lerobot
    """
    from vlcdata.commands.common import finish, job_options, job_settings, run_job
    from vlcdata.core.options import identity, render
    from vlcdata.core.splits import seeded_slots_rule
    from vlcdata.pipeline.job import DatasetJob, frame_info
    from vlcdata.sim import metaworld as sim
    from vlcdata.sources.metaworld import SOURCE_INFO, MetaWorldSource

    names = sim.resolve_tasks(values["tasks"], values["split"])
    s = from_values(MetaWorldSettings, values)
    job = job_settings(values, s.resolution, GenerationJobSettings)
    s = replace(s, tasks=",".join(names), split=None, task_names=names,
                split_rule=seeded_slots_rule(s.val_fraction, s.split_name))
    source = MetaWorldSource(s)
    command = render(s, job, out=out, skip=("val_fraction",) if s.split_name else ())
    manifest = run_job(DatasetJob(
        out_dir=out, source=source, units=source.plan(), fingerprint=identity(s, job), command=command,
        frame_info=frame_info(s.frames, s.resolution), sources={"metaworld": SOURCE_INFO}, desc="metaworld units",
        **job_options(job)))
    _warn_missing(manifest, s)
    finish(out, manifest, job.quiet)


def _warn_missing(manifest: dict[str, Any], s: MetaWorldSettings) -> None:
    """One warning per (task, kind) that has fewer episodes than asked for."""
    missing = Counter(r["item"].split("/slot")[0] for r in manifest["rejected"])
    for item, n in sorted(missing.items()):
        task, kind = item.split("/")
        wanted = s.successes if kind == "success" else s.failures
        typer.echo(f"warning: {task}: {wanted - n} of {wanted} {kind} episodes ({n} could not be generated; "
                   "see manifest.json 'rejected')", err=True)
