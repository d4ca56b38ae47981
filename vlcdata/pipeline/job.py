"""A dataset job: check OUT, run the units not yet done on an engine, finalize the format, post-steps, manifest.

A rerun skips units whose completion record and files are intact, so an interrupted run resumes without
redoing or duplicating work; the manifest is written last, so a dataset being (re)written never looks
complete. OUT's fingerprint (`.vlcdata/run.json`) refuses a different dataset in the same directory.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from vlcdata.core.errors import UserError
from vlcdata.core.fsutil import atomic_write_json, cleanup_tmp
from vlcdata.dataset.manifest import MANIFEST, build_manifest
from vlcdata.formats import make_sink
from vlcdata.pipeline.engines import Engine, make_engine
from vlcdata.pipeline.units import STATE_DIR, Source, UnitFailure, UnitRecord, UnitTask, WorkUnit, done_path

RUN_FILE = "run.json"

PostStep = Callable[[Path, dict[str, Any]], Any]  # (out_dir, manifest): runs after finalize, before the manifest


class RunFailed(Exception):
    """Units failed or too many items were bad; completed units stay and a rerun resumes."""


@dataclass
class DatasetJob:
    """Everything a generate/ingest command hands to `write_dataset`."""

    out_dir: Path
    source: Source
    units: list[WorkUnit]  # source.plan()
    fingerprint: dict[str, Any]  # what defines the dataset (not workers or verbosity)
    command: str
    storage: str = "webdataset"
    sink_options: dict[str, Any] = field(default_factory=dict)
    frame_info: dict[str, Any] = field(default_factory=dict)  # {stored_frames, height, width}
    sources: dict[str, Any] = field(default_factory=dict)  # per source dataset: citation, license, url
    workers: int = 1
    engine: str = "local"
    ray_address: str | None = None
    max_bad: float = 1.0
    overwrite: bool = False
    quiet: bool = False
    desc: str = "units"
    post_steps: tuple[PostStep, ...] = ()  # e.g. (vlcdata.dataset.card.write_card,)


def frame_info(frames: int, resolution: int, **extra: Any) -> dict[str, Any]:
    """The manifest's `frames` entry for square stored frames."""
    return {"stored_frames": frames, "height": resolution, "width": resolution, **extra}


def _record_intact(out_dir: Path, record: dict[str, Any], unit: WorkUnit) -> bool:
    if record.get("uid") != unit.uid or record.get("payload") != unit.payload:
        return False
    for f in record["files"]:
        p = out_dir / f["file"]
        if not p.is_file() or p.stat().st_size != f["bytes"]:
            return False
    return True


def load_done(out_dir: Path, units: list[WorkUnit]) -> dict[int, UnitRecord]:
    """Completion records of units that need no rerun."""
    done = {}
    for unit in units:
        path = done_path(out_dir, unit.index)
        if not path.is_file():
            continue
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError:
            continue
        if _record_intact(out_dir, record, unit):
            done[unit.index] = record
    return done


def prepare_out_dir(out_dir: Path, fingerprint: dict[str, Any], overwrite: bool = False) -> None:
    """Create or reopen OUT for this job; refuse a directory that holds something else."""
    out_dir = Path(out_dir)
    run_file = out_dir / STATE_DIR / RUN_FILE
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if overwrite:
            shutil.rmtree(out_dir)
        elif not run_file.is_file():
            raise UserError(f"--out {out_dir} is not empty and holds no vlcdata run; choose a new directory")
        else:
            previous = json.loads(run_file.read_text()).get("fingerprint")
            if previous != fingerprint:
                diff = sorted(k for k in set(previous or {}) | set(fingerprint)
                              if (previous or {}).get(k) != fingerprint.get(k))
                raise UserError(
                    f"--out {out_dir} holds a different dataset (differs in: {', '.join(diff)}); "
                    "use a new --out, or --overwrite to replace it"
                )
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / STATE_DIR).mkdir(exist_ok=True)
        atomic_write_json(run_file, {"fingerprint": fingerprint})
    except PermissionError:
        raise UserError(f"--out {out_dir} is not writable") from None
    except OSError as exc:
        raise UserError(f"--out {out_dir}: {exc.strerror}") from None
    cleanup_tmp(out_dir)


class _Progress:
    """The units bar, with episodes, rejects and episodes/s."""

    def __init__(self, total: int, done: int, desc: str, quiet: bool) -> None:
        self.bar = tqdm(total=total, initial=done, desc=desc, unit="unit", disable=quiet, dynamic_ncols=True)
        self.episodes = self.rejected = 0
        self.t0 = time.perf_counter()

    def update(self, record: UnitRecord) -> None:
        self.episodes += len(record["episodes"])
        self.rejected += len(record["rejected"])
        self.bar.update(1)
        rate = self.episodes / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.set_postfix(episodes=self.episodes, rejected=self.rejected, eps_per_s=f"{rate:.2f}")


def execute(units: list[WorkUnit], task: UnitTask, engine: Engine, out_dir: Path, *, desc: str = "units",
            quiet: bool = False) -> list[UnitRecord]:
    """Run every unit not yet complete on `engine`; returns all completion records in unit order."""
    done = load_done(Path(out_dir), units)
    todo = [u for u in units if u.index not in done]
    progress = _Progress(len(units), len(done), desc, quiet)
    failures: list[UnitFailure] = []
    for outcome in engine.run(todo, task):
        if isinstance(outcome, UnitFailure):
            failures.append(outcome)
            continue
        done[outcome["index"]] = outcome
        progress.update(outcome)
    progress.bar.close()
    if failures:
        raise RunFailed(f"{len(failures)} of {len(units)} units failed (rerun to resume); first: {failures[0]}")
    return [done[u.index] for u in units]


def write_dataset(job: DatasetJob) -> dict[str, Any]:
    """Run a whole job: check OUT, run units, finalize the sink, run the post-steps, write the manifest last."""
    out_dir = Path(job.out_dir)
    engine = make_engine(job.engine, job.workers, job.ray_address)
    prepare_out_dir(out_dir, job.fingerprint, job.overwrite)
    (out_dir / MANIFEST).unlink(missing_ok=True)  # a dataset being (re)written must not look complete
    sink = make_sink(job.storage, **job.sink_options)
    records = execute(job.units, UnitTask(job.source, sink, out_dir), engine, out_dir, desc=job.desc,
                      quiet=job.quiet)
    manifest = build_manifest(records, storage=job.storage, command=job.command,
                              config=job.fingerprint, frame_info=job.frame_info, sources=job.sources)
    totals = manifest["totals"]
    seen = totals["episodes"] + totals["rejected"]
    if seen and totals["rejected"] / seen > job.max_bad:
        raise RunFailed(f"{totals['rejected']} of {seen} items were bad (> --max-bad {job.max_bad:g}); "
                        f"first: {manifest['rejected'][0]['item']}: {manifest['rejected'][0]['reason']}")
    sink.finalize(out_dir, records)
    for step in job.post_steps:
        step(out_dir, manifest)
    atomic_write_json(out_dir / MANIFEST, manifest)
    return manifest
