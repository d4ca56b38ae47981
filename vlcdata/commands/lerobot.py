"""`vlcdata ingest lerobot`: an existing LeRobot dataset (local or from the Hub) -> a video-caption dataset."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from vlcdata.commands.common import JobSettings
from vlcdata.core.errors import UserError, cli_errors
from vlcdata.core.options import data_command, from_values
from vlcdata.sources.settings import LeRobotSettings


@cli_errors
@data_command(LeRobotSettings, JobSettings)
def ingest_lerobot(out: Path = typer.Option(..., "--out", help="Output dataset directory."), **values: Any) -> None:
    """Convert a LeRobot dataset (codebase v2.0, v2.1 or v3.0) into video-caption episodes.

    Each episode's instruction (its first task string that reads as one: annotations such as "valid" are
    skipped) becomes its caption; episodes the dataset marks as failed (a per-episode success/is_success
    field, per-frame next.success never true, or this project's own flags) become caption-less negatives.
    Only the --frames stored frames of --camera are decoded; `action` and `observation.state` are kept
    for them. Splits come from info.json. Work units are ranges of --episodes-per-unit episodes, on a local
    process pool or on Ray (--engine ray); an interrupted run resumes.

    Examples:

      vlcdata ingest lerobot --root /data/lerobot/droid --out data/droid

      vlcdata ingest lerobot --repo-id lerobot/taco_play --camera observation.images.rgb_static --out data/taco

      vlcdata ingest lerobot --root data/mw-lerobot --format webdataset --out data/mw-wds
    """
    from vlcdata.commands.common import finish, job_options, job_settings, run_job
    from vlcdata.core.options import identity, render
    from vlcdata.core.splits import split_rule
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes
    from vlcdata.pipeline.job import DatasetJob, frame_info
    from vlcdata.pipeline.outdir import check_inputs
    from vlcdata.sources import lerobot as src

    s = from_values(LeRobotSettings, values)
    job = job_settings(values, s.resolution)
    if s.root is not None:
        if not s.root.is_dir():
            raise UserError(f"--root {s.root} is not a directory")
        root, name, origin = s.root.resolve(), s.root.resolve().name, str(s.root.resolve())
        check_inputs(out, [("--root", root)])
    else:
        root = src.download(s.repo_id, s.revision, s.cache_dir, s.camera)
        name, origin = s.repo_id.split("/")[-1], f"https://huggingface.co/datasets/{s.repo_id}"
    eps = LeRobotEpisodes(root, camera=s.camera, name=name)
    total = len(eps) if s.limit is None else min(s.limit, len(eps))
    if total == 0:
        raise UserError(f"{origin} holds no episodes")
    s = replace(s, root=None if s.repo_id else Path(origin), origin=s.repo_id or origin, camera=eps.camera,
                split_rule="kept (re-ingesting vlc output)" if eps.ours else split_rule(s.val_fraction))
    payload = {"root": str(root), "camera": eps.camera, "name": name, "frames": s.frames, "resolution": s.resolution,
               "aspect": s.aspect, "val_fraction": s.val_fraction}
    source = src.LeRobotSource(total, s.episodes_per_unit, payload)
    manifest = run_job(DatasetJob(
        out_dir=out, source=source, units=source.plan(), fingerprint=identity(s, job), command=render(s, job, out=out),
        frame_info=frame_info(s.frames, s.resolution), sources={f"lerobot/{name}": src.source_info(eps, origin)},
        desc="lerobot units", inputs=(("--root" if s.repo_id is None else "--repo-id", root),), **job_options(job)))
    finish(out, manifest, job.quiet)
