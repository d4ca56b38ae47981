"""`vlcdata ingest vlmbench`: VLMbench episode folders -> a vlc dataset with the paper's test groups."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from vlcdata.commands.common import bound_option
from vlcdata.core.errors import UserError, cli_errors
from vlcdata.formats import FORMATS, check_format


def _parse_splits(splits: str | None) -> list[str] | None:
    if splits is None:
        return None
    names = [s.strip() for s in splits.split(",") if s.strip()]
    if not names:
        raise UserError("--splits is empty; give e.g. --splits train,val")
    return names


@cli_errors
def ingest_vlmbench(
    root: Path = typer.Option(..., "--root", help="VLMbench dataset root (holds train/, valid*/, test*/)."),
    out: Path = typer.Option(..., "--out", help="Output dataset directory (created; a rerun resumes)."),
    splits: str = typer.Option(None, "--splits",
                               help="Comma-separated splits: train, val, test, or folder names such as "
                                    "valid_unseen (default: every split folder present)."),
    camera: str = typer.Option("front", "--camera",
                               help="Camera to store: front, wrist, left_shoulder, right_shoulder, overhead."),
    frames: int = typer.Option(48, "--frames", min=1, help="Frames stored per episode (uniform over the video)."),
    resolution: int = typer.Option(224, "--resolution", min=8,
                                   help="Stored frame size: shorter side resized to this, centre-cropped square."),
    fmt: str = typer.Option("webdataset", "--format", help=f"Output format: {' or '.join(FORMATS)}."),
    workers: int = typer.Option(min(4, os.cpu_count() or 1), "--workers",
                                help="Parallel worker processes (0: run inline)."),
    engine: str = typer.Option("local", "--engine", help="local (process pool) or ray."),
    ray_address: str = typer.Option(None, "--ray-address", help="Ray cluster address (with --engine ray)."),
    max_bad: float = typer.Option(0.05, "--max-bad", min=0.0, max=1.0,
                                  help="Fail the run if more than this fraction of episodes is bad."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing, different dataset in --out "
                                   "(only a directory a vlcdata run wrote)."),
    bound: list[str] = bound_option(),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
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
    from vlcdata.commands.common import run_job
    from vlcdata.core.limits import parse_limits
    from vlcdata.pipeline.job import DatasetJob, frame_info
    from vlcdata.pipeline.outdir import check_inputs
    from vlcdata.sources.vlmbench import CITATION, SOURCE, VLMbenchSource

    check_format(fmt, resolution)
    split_names = _parse_splits(splits)
    root = root.expanduser().resolve()
    limits = parse_limits(bound)
    check_inputs(out, [("--root", root)])  # before planning: the plan lists --root, which must not hold --out
    source = VLMbenchSource(root, tuple(split_names) if split_names else None, camera=camera, frames=frames,
                            resolution=resolution)
    units = source.plan()
    fingerprint = {"source": SOURCE, "root": str(root), "splits": sorted({u.payload["layout_split"] for u in units}),
                   "units": len(units), "camera": camera,
                   "frames": frames, "resolution": resolution, "format": fmt}
    command = (f"vlcdata ingest vlmbench --root {root} --out {out} --camera {camera} --frames {frames} "
               f"--resolution {resolution} --format {fmt}" + (f" --splits {splits}" if splits else ""))
    job = DatasetJob(
        out_dir=out, source=source, units=units, fingerprint=fingerprint, command=command, storage=fmt,
        frame_info=frame_info(frames, resolution), sources={SOURCE: CITATION}, workers=workers, engine=engine,
        ray_address=ray_address, max_bad=max_bad, overwrite=overwrite, quiet=quiet, desc="vlmbench variations",
        inputs=(("--root", root),), limits=limits,
    )
    manifest = run_job(job)
    t = manifest["totals"]
    typer.echo(f"wrote {out}: {t['episodes']} episodes ({t['successes']} successes, {t['failures']} failures) "
               f"in {t['groups']} groups, {t['rejected']} rejected")
