"""`vlcdata ingest openx`: Open X-Embodiment RLDS datasets -> a vlc video-caption dataset."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from vlcdata.commands.common import bound_option
from vlcdata.core.errors import UserError, cli_errors
from vlcdata.formats import FORMATS, check_format


def _data_dir(value: str) -> str:
    """Local paths are made absolute (stable fingerprint); URLs such as gs://... pass through unchanged."""
    if "://" in value:
        return value.rstrip("/")
    return str(Path(value).expanduser().resolve())


@cli_errors
def ingest_openx(
    data_dir: str = typer.Option(..., "--data-dir",
                                 help="Directory holding <dataset>/<version>/ TFDS folders (local or gs://...)."),
    datasets: str = typer.Option("language", "--datasets",
                                 help="`language` (the data dir's language-annotated datasets: the catalog's "
                                      "language subset and every uncatalogued builder with an instruction "
                                      "feature) or comma-separated dataset names (any builder in the data dir)."),
    camera: str = typer.Option(None, "--camera",
                               help="Camera key under steps/observation/ for every chosen dataset (default: the "
                                    "catalog's, else the first third-person 3-channel image in features.json)."),
    instruction_key: str = typer.Option(None, "--instruction-key",
                                        help="Instruction feature (e.g. steps/language_instruction, or a name "
                                             "under steps/ or steps/observation/) for every chosen dataset."),
    out: Path = typer.Option(None, "--out", help="Output dataset directory (created; a rerun resumes)."),
    list_only: bool = typer.Option(False, "--list",
                                   help="Print every builder in --data-dir (catalogued or not): version, files, "
                                        "episodes per split, the camera and instruction it would be read with (or "
                                        "why it cannot be), and what --datasets would read; convert nothing."),
    frames: int = typer.Option(48, "--frames", min=1, help="Frames stored per episode (uniform over the video)."),
    resolution: int = typer.Option(224, "--resolution", min=8, help="Stored frames are RESOLUTION x RESOLUTION."),
    aspect: str = typer.Option("crop", "--aspect",
                               help="Non-square cameras: crop (centre crop of the short side, default) or pad "
                                    "(whole frame, black borders)."),
    val_fraction: float = typer.Option(0.0, "--val-fraction", min=0.0, max=1.0,
                                       help="Re-split: move this fraction of the train episodes (chosen by key "
                                            "hash) to val. Default 0: every episode keeps its RLDS split."),
    fmt: str = typer.Option("webdataset", "--format", help=f"Output format: {' or '.join(FORMATS)}."),
    workers: int = typer.Option(min(4, os.cpu_count() or 1), "--workers",
                                help="Parallel worker processes (0: run inline)."),
    engine: str = typer.Option("local", "--engine", help="local (process pool) or ray."),
    ray_address: str = typer.Option(None, "--ray-address",
                                    help="Ray cluster address with --engine ray (e.g. auto); default: a local Ray."),
    max_bad: float = typer.Option(0.25, "--max-bad", min=0.0, max=1.0,
                                  help="Fail the run if more than this fraction of episodes is skipped (bad data or "
                                       "no instruction)."),
    catalog: Path = typer.Option(None, "--catalog", help="Dataset catalog (default: manifests/openx.yaml)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing, different dataset in --out "
                                   "(only a directory a vlcdata run wrote)."),
    bound: list[str] = bound_option(),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Convert Open X-Embodiment RLDS datasets into captioned videos (WebDataset shards or LeRobot).

    Per episode: the first non-empty instruction is the caption (an episode without one is skipped and
    listed), the primary third-person camera's frames are subsampled to --frames steps, and only those
    images are decoded, resized to --resolution (square; --aspect crop or pad); the action and state of
    those steps are kept. Which camera and instruction: manifests/openx.yaml's entry, else found in the
    builder's features.json (any RLDS builder directory can be read; --list shows the choice), else
    --camera / --instruction-key. Episodes keep their RLDS split (train/val/test); --val-fraction
    re-splits train. Episodes are demonstrations: success = true. One work unit per input TFRecord file, on a local
    process pool or on Ray (`--engine ray`, needs the ray extra: pip install '.\\[ray]'); an interrupted run
    resumes. Needs the openx extra (TensorFlow + tensorflow-datasets): pip install '.\\[openx]'.

    Examples:

      vlcdata ingest openx --data-dir /data/open_x --list

      vlcdata ingest openx --data-dir /data/open_x --datasets language --out data/openx

      vlcdata ingest openx --data-dir /data/open_x --datasets fractal20220817_data,bridge --out data/openx-small

      vlcdata ingest openx --data-dir /data/octo --datasets bridge_dataset --camera image_0 --out data/bridge

      vlcdata ingest openx --data-dir gs://gresearch/robotics --datasets taco_play --out data/taco

      vlcdata ingest openx --data-dir /data/open_x --out data/openx --engine ray --ray-address auto
    """
    from vlcdata.commands.common import check_aspect
    from vlcdata.core.limits import parse_limits
    from vlcdata.core.splits import split_rule
    from vlcdata.sources import openx as src

    check_aspect(aspect)
    limits = parse_limits(bound)
    check_format(fmt, resolution)
    if engine not in ("local", "ray"):
        raise UserError(f"unknown --engine {engine!r}; choose local or ray")
    if engine == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise UserError("--engine ray needs Ray: pip install '.[ray]'") from None
    root = _data_dir(data_dir)
    cat = src.load_catalog(catalog)
    if list_only:
        typer.echo(src.describe(root, cat, datasets, camera, instruction_key))
        return
    if out is None:
        raise UserError("--out is required (or use --list)")
    chosen = src.select_datasets(datasets, cat, src.scan_data_dir(root, {n: s.version for n, s in cat.items()}),
                                 camera, instruction_key)
    opts = src.Options(frames=frames, resolution=resolution, aspect=aspect, val_fraction=val_fraction)
    source = src.OpenXSource(tuple(chosen), opts)
    units = source.plan()
    if not units:
        raise UserError("the chosen datasets list no TFRecord files in their dataset_info.json")
    fingerprint = {"source": src.SOURCE, "data_dir": root,
                   "datasets": {s.name: f.version for s, f in chosen}, "units": len(units),
                   "keys": {s.name: {"camera": s.image_key, "instruction": s.instruction_path} for s, _ in chosen},
                   "frames": frames, "resolution": resolution, "aspect": aspect, "val_fraction": val_fraction,
                   "split_rule": split_rule(val_fraction), "format": fmt}
    command = (f"vlcdata ingest openx --data-dir {root} --datasets {datasets} --out {out} --frames {frames} "
               f"--resolution {resolution} --aspect {aspect} --val-fraction {val_fraction:g} --format {fmt}"
               + (f" --camera {camera}" if camera else "")
               + (f" --instruction-key {instruction_key}" if instruction_key else ""))
    from vlcdata.commands.common import run_job
    from vlcdata.pipeline.job import DatasetJob, frame_info

    job = DatasetJob(
        out_dir=out, source=source, units=units, fingerprint=fingerprint, command=command, storage=fmt,
        frame_info=frame_info(frames, resolution, aspect=aspect),
        sources={s.name: s.source_info() for s, _ in chosen}, workers=workers, engine=engine,
        ray_address=ray_address, max_bad=max_bad, overwrite=overwrite, quiet=quiet, desc="openx files",
        inputs=(("--data-dir", root), ("--catalog", catalog)), limits=limits,
    )
    manifest = run_job(job)
    t = manifest["totals"]
    per = ", ".join(f"{k} {v['episodes']}" for k, v in manifest["by_dataset"].items())
    typer.echo(f"wrote {out}: {t['episodes']} episodes, {t['frames']} frames ({per}); {t['rejected']} skipped")
