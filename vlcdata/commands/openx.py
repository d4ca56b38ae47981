"""`vlcdata ingest openx`: Open X-Embodiment RLDS datasets -> a vlc video-caption dataset."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from vlcdata.commands.common import JobSettings, job_settings
from vlcdata.core.errors import UserError, cli_errors
from vlcdata.core.options import data_command, from_values
from vlcdata.sources.settings import OpenXSettings


def _data_dir(value: str) -> str:
    """Local paths are made absolute (stable fingerprint); URLs such as gs://... pass through unchanged."""
    if "://" in value:
        return value.rstrip("/")
    return str(Path(value).expanduser().resolve())


@cli_errors
@data_command(OpenXSettings, JobSettings)
def ingest_openx(out: Path = typer.Option(None, "--out", help="Output dataset directory (created; a rerun resumes)."),
                 **values: Any) -> None:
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
    from vlcdata.sources import openx as src

    s = from_values(OpenXSettings, values)
    job = job_settings(values, s.resolution)
    s = replace(s, data_dir=_data_dir(s.data_dir))
    cat = src.load_catalog(s.catalog)
    if s.list_only:
        typer.echo(src.describe(s.data_dir, cat, s.datasets, s.camera, s.instruction_key))
        return
    if out is None:
        raise UserError("--out is required (or use --list)")
    chosen = src.select_datasets(s.datasets, cat, src.scan_data_dir(s.data_dir, {n: c.version for n, c in cat.items()}),
                                 s.camera, s.instruction_key)
    source = src.OpenXSource(tuple(chosen), src.Options(frames=s.frames, resolution=s.resolution, aspect=s.aspect,
                                                        val_fraction=s.val_fraction))
    units = source.plan()
    if not units:
        raise UserError("the chosen datasets list no TFRecord files in their dataset_info.json")
    _run(out, s, job, source, units, chosen)


def _run(out: Path, s: OpenXSettings, job: JobSettings, source: Any, units: list, chosen: list) -> None:
    """Write the dataset of the planned `units`, then its one-line summary."""
    from vlcdata.commands.common import job_options, run_job
    from vlcdata.core.options import identity, render
    from vlcdata.core.splits import split_rule
    from vlcdata.pipeline.job import DatasetJob, frame_info

    s = replace(s, dataset_versions={spec.name: f.version for spec, f in chosen}, units=len(units),
                keys={spec.name: {"camera": spec.image_key, "instruction": spec.instruction_path}
                      for spec, _ in chosen}, split_rule=split_rule(s.val_fraction))
    manifest = run_job(DatasetJob(
        out_dir=out, source=source, units=units, fingerprint=identity(s, job), command=render(s, job, out=out),
        frame_info=frame_info(s.frames, s.resolution, aspect=s.aspect),
        sources={spec.name: spec.source_info() for spec, _ in chosen}, desc="openx files",
        inputs=(("--data-dir", s.data_dir), ("--catalog", s.catalog)), **job_options(job)))
    t = manifest["totals"]
    per = ", ".join(f"{k} {v['episodes']}" for k, v in manifest["by_dataset"].items())
    typer.echo(f"wrote {out}: {t['episodes']} episodes, {t['frames']} frames ({per}); {t['rejected']} skipped")
