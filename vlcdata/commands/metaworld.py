"""`vlcdata generate metaworld`: successes from scripted experts, failures from noisy experts."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import typer

from vlcdata.commands.common import bound_option
from vlcdata.core.errors import UserError, cli_errors
from vlcdata.formats import check_format


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise UserError(message)


@cli_errors
def generate(
    out: Path = typer.Option(..., "--out", help="Output dataset directory."),
    tasks: str = typer.Option(None, "--tasks", help="'all' or comma-separated V3 task names (e.g. reach-v3,push-v3)."),
    split: str = typer.Option(None, "--split", help="A task split from manifests/metaworld.json: mw50, mw40 or mw10."),
    successes: int = typer.Option(40, "--successes", help="Successful expert episodes per task."),
    failures: int = typer.Option(32, "--failures", help="Failed noisy-expert episodes per task."),
    noise: float = typer.Option(0.7, "--noise", help="Probability that a failure run's action is uniform random."),
    failure_steps: int = typer.Option(200, "--failure-steps", help="Length of a failure run (steps)."),
    expert_max_steps: int = typer.Option(500, "--expert-max-steps", help="Give up an expert run after this."),
    success_tail: int = typer.Option(5, "--success-tail", help="Steps kept after the success flag first rises."),
    max_draws: int = typer.Option(50, "--max-draws",
                                  help="Seeds drawn per episode before giving it up (reported as rejected)."),
    seed: int = typer.Option(0, "--seed", help="Base seed: every episode's seeds derive from it."),
    frames: int = typer.Option(48, "--frames", help="Stored frames per episode (K)."),
    resolution: int = typer.Option(224, "--resolution", help="Frame height and width in pixels."),
    camera: str = typer.Option("corner", "--camera", help="Fixed camera: corner, corner2, corner3, corner4, topview."),
    full_quality: bool = typer.Option(False, "--full-quality",
                                      help="Render as shipped (multisampling, shadows, reflections; ~7x slower)."),
    val_fraction: float = typer.Option(0.1, "--val-fraction",
                                       help="Fraction of each task's episodes put in split 'val' (rest 'train')."),
    split_name: str = typer.Option(None, "--split-name", help="Put every episode in this split (e.g. test)."),
    episodes_per_unit: int = typer.Option(4, "--episodes-per-unit", help="Episodes per work unit (resume grain)."),
    fmt: str = typer.Option("webdataset", "--format", help="Output format: webdataset or lerobot."),
    workers: int = typer.Option(os.cpu_count() or 1, "--workers", help="Worker processes (0: run inline)."),
    engine: str = typer.Option("local", "--engine", help="local (process pool) or ray (the same units on Ray)."),
    ray_address: str = typer.Option(None, "--ray-address", help="Ray cluster address (with --engine ray)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing different dataset at --out "
                                   "(only a directory a vlcdata run wrote)."),
    bound: list[str] = bound_option(),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary."),
) -> None:
    """Generate Meta-World videos: expert successes (captioned) and noisy-expert failures (no caption).

    Each episode starts from a seeded initial configuration; only the K stored frames are rendered.
    Rerunning an interrupted command resumes it; the same arguments give byte-identical shards.

    Examples:

      vlcdata generate metaworld --tasks all --successes 40 --failures 32 --noise 0.7 --out data/mw50

      vlcdata generate metaworld --split mw40 --successes 40 --failures 32 --out data/mw40

      vlcdata generate metaworld --split mw10 --split-name test --out data/mw10

      vlcdata generate metaworld --tasks reach-v3 --successes 4 --failures 4 --format lerobot --out data/mw-lerobot
    """
    from vlcdata.commands.common import run_job
    from vlcdata.core.limits import parse_limits
    from vlcdata.core.splits import seeded_slots_rule
    from vlcdata.dataset.summary import summary_text
    from vlcdata.pipeline.job import DatasetJob, frame_info
    from vlcdata.sim import metaworld as sim
    from vlcdata.sources.metaworld import SOURCE_INFO, MetaWorldSource

    task_names = sim.resolve_tasks(tasks, split)
    _check(successes >= 0 and failures >= 0, "--successes and --failures must be >= 0")
    _check(successes + failures > 0, "nothing to generate: --successes and --failures are both 0")
    _check(0.0 <= noise <= 1.0, f"--noise must be in [0, 1], got {noise:g}")
    _check(failure_steps >= 1 and expert_max_steps >= 1, "--failure-steps and --expert-max-steps must be >= 1")
    _check(expert_max_steps <= 500, "--expert-max-steps must be <= 500 (Meta-World's episode limit)")
    _check(failure_steps <= 500, "--failure-steps must be <= 500 (Meta-World's episode limit)")
    _check(success_tail >= 0, "--success-tail must be >= 0")
    _check(max_draws >= 1, "--max-draws must be >= 1")
    _check(seed >= 0, "--seed must be >= 0")
    _check(frames >= 1, "--frames must be >= 1")
    _check(16 <= resolution <= 2048, "--resolution must be between 16 and 2048")
    _check(camera in sim.CAMERAS, f"unknown --camera {camera!r}; choose one of {', '.join(sim.CAMERAS)}")
    _check(0.0 <= val_fraction < 1.0, "--val-fraction must be in [0, 1)")
    _check(split_name is None or (split_name.isidentifier() and split_name.islower()),
           "--split-name must be a lower-case word such as train, val or test")
    _check(episodes_per_unit >= 1, "--episodes-per-unit must be >= 1")
    check_format(fmt, resolution)
    _check(workers >= 0, "--workers must be >= 0")

    config = {"seed": seed, "noise": noise, "failure_steps": failure_steps, "expert_max_steps": expert_max_steps,
              "success_tail": success_tail, "max_draws": max_draws, "frames": frames, "resolution": resolution,
              "camera": camera, "full_quality": full_quality}
    source = MetaWorldSource(tuple(task_names), successes, failures, config, val_fraction=val_fraction,
                             split_name=split_name, per_unit=episodes_per_unit)
    fingerprint = {"source": "metaworld", "tasks": task_names, "successes": successes, "failures": failures,
                   **config, "val_fraction": val_fraction, "split_name": split_name,
                   "split_rule": seeded_slots_rule(val_fraction, split_name),
                   "episodes_per_unit": episodes_per_unit, "format": fmt}
    command = (f"vlcdata generate metaworld --tasks {','.join(task_names)} --successes {successes} "
               f"--failures {failures} --noise {noise:g} --failure-steps {failure_steps} "
               f"--expert-max-steps {expert_max_steps} --success-tail {success_tail} --max-draws {max_draws} "
               f"--seed {seed} --frames {frames} --resolution {resolution} --camera {camera}"
               + (" --full-quality" if full_quality else "")
               + (f" --split-name {split_name}" if split_name else f" --val-fraction {val_fraction:g}")
               + f" --episodes-per-unit {episodes_per_unit} --format {fmt} --out {out}")
    job = DatasetJob(
        out_dir=out, source=source, units=source.plan(), fingerprint=fingerprint, command=command, storage=fmt,
        frame_info=frame_info(frames, resolution), sources={"metaworld": SOURCE_INFO}, workers=workers,
        engine=engine, ray_address=ray_address, overwrite=overwrite, quiet=quiet, desc="metaworld units",
        limits=parse_limits(bound),
    )
    manifest = run_job(job)
    missing = Counter(r["item"].split("/slot")[0] for r in manifest["rejected"])
    for item, n in sorted(missing.items()):
        task, kind = item.split("/")
        wanted = successes if kind == "success" else failures
        typer.echo(f"warning: {task}: {wanted - n} of {wanted} {kind} episodes ({n} could not be generated; "
                   "see manifest.json 'rejected')", err=True)
    if not quiet:
        typer.echo(summary_text(manifest))
    typer.echo(f"wrote {out}")
