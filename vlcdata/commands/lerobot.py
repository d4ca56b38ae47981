"""`vlcdata ingest lerobot`: an existing LeRobot dataset (local or from the Hub) -> a video-caption dataset."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from vlcdata.commands.common import bound_option
from vlcdata.core.errors import UserError, cli_errors
from vlcdata.formats import check_format


@cli_errors
def ingest_lerobot(
    out: Path = typer.Option(..., "--out", help="Output dataset directory."),
    root: Path = typer.Option(None, "--root", help="Local LeRobot dataset (the directory holding meta/info.json)."),
    repo_id: str = typer.Option(None, "--repo-id", help="Hugging Face Hub dataset id, e.g. lerobot/taco_play "
                                "(downloaded when online; a cached copy is used offline)."),
    revision: str = typer.Option(None, "--revision", help="Hub revision (branch, tag such as v3.0, or commit)."),
    cache_dir: Path = typer.Option(None, "--cache-dir", help="Where Hub downloads go (default: the HF cache)."),
    camera: str = typer.Option(None, "--camera", help="Video/image feature key, e.g. observation.images.top "
                               "(default: the first declared camera whose files exist, videos first)."),
    frames: int = typer.Option(48, "--frames", min=1, help="Stored frames per episode (K), uniform over it."),
    resolution: int = typer.Option(224, "--resolution", min=8, help="Stored frames are RESOLUTION x RESOLUTION."),
    aspect: str = typer.Option("crop", "--aspect", help="Non-square frames: crop (centre square) or pad (borders)."),
    val_fraction: float = typer.Option(0.0, "--val-fraction", min=0.0, max=1.0,
                                       help="Re-split: move this fraction of the source's train episodes (by key "
                                            "hash) to val. Default 0: info.json's splits are kept."),
    limit: int = typer.Option(None, "--limit", min=1, help="Only the first N episodes (try a large dataset)."),
    episodes_per_unit: int = typer.Option(50, "--episodes-per-unit", min=1, help="Episodes per work unit "
                                          "(resume grain; each unit writes its own shard/video)."),
    fmt: str = typer.Option("webdataset", "--format", help="Output format: webdataset or lerobot."),
    workers: int = typer.Option(os.cpu_count() or 1, "--workers", min=0, help="Worker processes (0: run inline)."),
    max_bad: float = typer.Option(0.25, "--max-bad", min=0.0, max=1.0,
                                  help="Fail the run when more than this fraction of episodes is unreadable."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing different dataset at --out "
                                   "(only a directory a vlcdata run wrote)."),
    bound: list[str] = bound_option(),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary."),
) -> None:
    """Convert a LeRobot dataset (codebase v2.0, v2.1 or v3.0) into video-caption episodes.

    Each episode's instruction (its first task string that reads as one: annotations such as "valid" are
    skipped) becomes its caption; episodes the dataset marks as failed (a per-episode success/is_success
    field, per-frame next.success never true, or this project's own flags) become caption-less negatives.
    Only the --frames stored frames of --camera are decoded; `action` and `observation.state` are kept
    for them. Splits come from info.json. Work units are ranges of --episodes-per-unit episodes; an
    interrupted run resumes.

    Examples:

      vlcdata ingest lerobot --root /data/lerobot/droid --out data/droid

      vlcdata ingest lerobot --repo-id lerobot/taco_play --camera observation.images.rgb_static --out data/taco

      vlcdata ingest lerobot --root data/mw-lerobot --format webdataset --out data/mw-wds
    """
    from vlcdata.commands.common import check_aspect, run_job
    from vlcdata.core.limits import parse_limits
    from vlcdata.core.splits import split_rule
    from vlcdata.dataset.summary import summary_text
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes
    from vlcdata.pipeline.job import DatasetJob, frame_info
    from vlcdata.pipeline.outdir import check_inputs
    from vlcdata.sources import lerobot as src

    if (root is None) == (repo_id is None):
        raise UserError("give exactly one of --root (a local dataset) or --repo-id (a Hub dataset)")
    check_aspect(aspect)
    limits = parse_limits(bound)
    check_format(fmt, resolution)
    if root is not None:
        if not root.is_dir():
            raise UserError(f"--root {root} is not a directory")
        root, name, origin = root.resolve(), root.resolve().name, str(root.resolve())
        check_inputs(out, [("--root", root)])
    else:
        root = src.download(repo_id, revision, cache_dir, camera)
        name, origin = repo_id.split("/")[-1], f"https://huggingface.co/datasets/{repo_id}"
    eps = LeRobotEpisodes(root, camera=camera, name=name)
    for line in src.warning_lines(eps):
        typer.echo(line, err=True)
    total = len(eps) if limit is None else min(limit, len(eps))
    if total == 0:
        raise UserError(f"{origin} holds no episodes")
    payload = {"root": str(root), "camera": eps.camera, "name": name, "frames": frames, "resolution": resolution,
               "aspect": aspect, "val_fraction": val_fraction}
    source = src.LeRobotSource(total, episodes_per_unit, payload)
    fingerprint = {"source": "lerobot", "origin": repo_id or origin, "revision": revision, "camera": eps.camera,
                   "frames": frames, "resolution": resolution, "aspect": aspect, "val_fraction": val_fraction,
                   "split_rule": "kept (re-ingesting vlc output)" if eps.ours else split_rule(val_fraction),
                   "limit": limit, "episodes_per_unit": episodes_per_unit, "format": fmt}
    command = ("vlcdata ingest lerobot " + (f"--repo-id {repo_id}" if repo_id else f"--root {origin}")
               + (f" --revision {revision}" if revision else "") + f" --camera {eps.camera} --frames {frames} "
               f"--resolution {resolution} --aspect {aspect} --val-fraction {val_fraction:g}"
               + (f" --limit {limit}" if limit else "") + f" --episodes-per-unit {episodes_per_unit} "
               f"--format {fmt} --out {out}")
    job = DatasetJob(
        out_dir=out, source=source, units=source.plan(), fingerprint=fingerprint, command=command, storage=fmt,
        frame_info=frame_info(frames, resolution),
        sources={f"lerobot/{name}": src.source_info(eps, origin)}, workers=workers, max_bad=max_bad,
        overwrite=overwrite, quiet=quiet, desc="lerobot units",
        inputs=(("--root" if repo_id is None else "--repo-id", root),), limits=limits,
    )
    manifest = run_job(job)
    if not quiet:
        typer.echo(summary_text(manifest))
    typer.echo(f"wrote {out}")
