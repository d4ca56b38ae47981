"""`vlcdata ingest vlmbench`: VLMbench episode folders -> a vlc dataset with the paper's test groups."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from vlcdata.commands.common import JobSettings
from vlcdata.core.errors import cli_errors
from vlcdata.core.options import data_command, from_values
from vlcdata.sources.settings import VLMbenchSettings


@cli_errors
@data_command(VLMbenchSettings, JobSettings)
def ingest_vlmbench(out: Path = typer.Option(..., "--out", help="Output dataset directory (created; a rerun resumes)."),
                    **values: Any) -> None:
    """Convert VLMbench (RLBench-layout) episodes into WebDataset shards or a LeRobot dataset.

    Successes are captioned with the first of their Demo's high_level_instructions.
    Fail cases become negatives: no caption, success false.
    All episodes of one variation folder share a group id (the paper's test groups, for group accuracy).
    low_dim_obs.pkl is read with a restricted unpickler: RLBench is not imported and no code in the file runs.
    Bad episodes are skipped and listed in manifest.json; an interrupted run resumes.

    Examples:

      vlcdata ingest vlmbench --root /data/vlmbench --out data/vlmbench --camera front

      vlcdata ingest vlmbench --root /data/vlmbench --splits test --out data/vlmbench-test

      vlcdata ingest vlmbench --root /data/vlmbench --out data/vlmbench-lr --format lerobot --workers 8
    """
    from vlcdata.commands.common import job_options, job_settings, run_job
    from vlcdata.core.options import identity, render
    from vlcdata.pipeline.job import DatasetJob, frame_info
    from vlcdata.pipeline.outdir import check_inputs
    from vlcdata.sources.vlmbench import CITATION, SOURCE, VLMbenchSource

    s = from_values(VLMbenchSettings, values)
    job = job_settings(values, s.resolution)
    split_names = s.split_list()
    s = replace(s, root=s.root.expanduser().resolve())
    check_inputs(out, [("--root", s.root)])  # before planning: the plan lists --root, which must not hold --out
    source = VLMbenchSource(s.root, tuple(split_names) if split_names else None, camera=s.camera, frames=s.frames,
                            resolution=s.resolution)
    units = source.plan()
    s = replace(s, split_names=sorted({u.payload["layout_split"] for u in units}), units=len(units))
    manifest = run_job(DatasetJob(
        out_dir=out, source=source, units=units, fingerprint=identity(s, job), command=render(s, job, out=out),
        frame_info=frame_info(s.frames, s.resolution), sources={SOURCE: CITATION}, desc="vlmbench variations",
        inputs=(("--root", s.root),), **job_options(job)))
    t = manifest["totals"]
    typer.echo(f"wrote {out}: {t['episodes']} episodes ({t['successes']} successes, {t['failures']} failures) "
               f"in {t['groups']} groups, {t['rejected']} rejected")
