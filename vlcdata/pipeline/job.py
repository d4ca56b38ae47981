"""A dataset job: check OUT, run the units not yet done on an engine, finalize the format, post-steps, manifest.

A rerun skips units whose completion record is intact, whose files still have the recorded size and
checksum, and whose rejected items' source files (`watch`: size and mtime) are unchanged, so an
interrupted run resumes without redoing or duplicating work, and a source fixed after a rejection is read
again; the manifest is written last, so a dataset being (re)written never looks complete. What OUT may
hold, the lock and `--overwrite` are `vlcdata.pipeline.outdir`'s. A run that stores no episode fails: an
empty dataset is never "done".
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from vlcdata.core import limits as limits_mod
from vlcdata.core import safejson
from vlcdata.core.errors import DataError
from vlcdata.core.fsutil import UnsafePath, atomic_write_json, checked_path, sha256_file
from vlcdata.dataset.manifest import MANIFEST, build_manifest
from vlcdata.formats import make_sink
from vlcdata.pipeline.engines import Engine, make_engine
from vlcdata.pipeline.outdir import RUN_FILE, prepare_out_dir  # noqa: F401 - RUN_FILE: the job's public names
from vlcdata.pipeline.units import Source, UnitFailure, UnitRecord, UnitTask, WorkUnit, done_path, file_signature

PostStep = Callable[[Path, dict[str, Any]], Any]  # (out_dir, manifest): runs after finalize, before the manifest
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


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
    inputs: tuple[tuple[str, Any], ...] = ()  # (option, path) of every input: OUT must lie apart from them
    limits: limits_mod.Limits = field(default_factory=limits_mod.Limits)


def frame_info(frames: int, resolution: int, **extra: Any) -> dict[str, Any]:
    """The manifest's `frames` entry for square stored frames."""
    return {"stored_frames": frames, "height": resolution, "width": resolution, **extra}


_SUMMARY_FIELDS = {"key": str, "split": str, "dataset": str, "task": str, "success": bool, "captioned": bool,
                   "num_frames": int, "num_steps": int}


def _record_intact(out_dir: Path, record: Any, unit: WorkUnit) -> bool:
    """The record is this unit's, well formed, and every file it lists is on disk with its size and sha256."""
    if not isinstance(record, dict) or record.get("index") != unit.index or record.get("uid") != unit.uid \
            or record.get("payload") != unit.payload:
        return False
    files, episodes, rejected = record.get("files"), record.get("episodes"), record.get("rejected")
    if not (isinstance(files, list) and isinstance(episodes, list) and isinstance(rejected, list)):
        return False
    if not all(isinstance(e, dict) and all(isinstance(e.get(k), t) for k, t in _SUMMARY_FIELDS.items())
               for e in episodes) or not all(isinstance(r, dict) for r in rejected):
        return False
    watch = record.get("watch", {})
    if not isinstance(watch, dict) or any(file_signature(p) != sig for p, sig in watch.items()):
        return False  # a source file of a rejected item changed (restored, re-downloaded): retry the unit
    for f in files:
        if not isinstance(f, dict) or not isinstance(f.get("file"), str) or not isinstance(f.get("bytes"), int):
            return False
        try:
            p = checked_path(out_dir, f["file"])
        except UnsafePath:
            return False
        if not p.is_file() or p.is_symlink() or p.stat().st_size != f["bytes"] or sha256_file(p) != f.get("sha256"):
            return False
    return True


def load_done(out_dir: Path, units: list[WorkUnit]) -> dict[int, UnitRecord]:
    """Completion records of units that need no rerun; a damaged or stale record means: run the unit again."""
    done = {}
    for unit in units:
        path = done_path(out_dir, unit.index)
        if not path.is_file():
            continue
        try:
            record = safejson.load_file(path)
        except DataError:
            continue
        if _record_intact(out_dir, record, unit):
            done[unit.index] = record
    return done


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
    full = [f for f in failures if f.errno in DISK_FULL]
    if full:
        raise RunFailed(f"no space left on the device of {out_dir}: {len(failures)} of {len(units)} units could "
                        f"not be written (first: {full[0].uid}); free space and rerun to resume")
    if failures:
        raise RunFailed(f"{len(failures)} of {len(units)} units failed (rerun to resume); first: {failures[0]}")
    return [done[u.index] for u in units]


def write_dataset(job: DatasetJob) -> dict[str, Any]:
    """Run a whole job: check and lock OUT, run units, finalize the sink, run the post-steps, write the
    manifest last."""
    out_dir = Path(job.out_dir)
    engine = make_engine(job.engine, job.workers, job.ray_address)
    with limits_mod.use(job.limits), prepare_out_dir(out_dir, job.fingerprint, job.overwrite, job.inputs):
        try:
            return _write_locked(job, out_dir, engine)
        except UnsafePath as exc:  # a path under OUT leads elsewhere (a symlink placed after the run began)
            raise RunFailed(f"--out {out_dir}: {exc}; remove what leads outside it and rerun") from None
        except OSError as exc:  # finalize, post-steps, manifest: the machine failed, not the input
            where = exc.filename or out_dir
            hint = "free space and rerun" if exc.errno in DISK_FULL else "fix it and rerun"
            raise RunFailed(f"cannot write {where} ({exc.strerror or exc}); {hint} to resume") from None


def _retry_hint(records: list[UnitRecord]) -> str:
    """How a rerun treats the rejected items: retried once their source files change, or with --overwrite."""
    if any(r.get("watch") for r in records):
        return ("; after fixing the source, rerun the same command: rejected items are retried when their files "
                "change (--overwrite retries everything)")
    return "; rejected items are kept as rejected by a rerun: --overwrite retries them"


def _write_locked(job: DatasetJob, out_dir: Path, engine: Engine) -> dict[str, Any]:
    (out_dir / MANIFEST).unlink(missing_ok=True)  # a dataset being (re)written must not look complete
    sink = make_sink(job.storage, **job.sink_options)
    records = execute(job.units, UnitTask(job.source, sink, out_dir, job.limits), engine, out_dir, desc=job.desc,
                      quiet=job.quiet)
    manifest = build_manifest(records, storage=job.storage, command=job.command,
                              config=job.fingerprint, frame_info=job.frame_info, sources=job.sources,
                              limits=job.limits.as_dict())
    totals = manifest["totals"]
    seen = totals["episodes"] + totals["rejected"]
    first = (f"; first: {manifest['rejected'][0]['item']}: {manifest['rejected'][0]['reason']}"
             if manifest["rejected"] else "")
    retry = _retry_hint(records)
    if totals["episodes"] == 0:
        raise RunFailed(f"no episode was stored ({totals['rejected']} items rejected{first}){retry}")
    if seen and totals["rejected"] / seen > job.max_bad:
        raise RunFailed(f"{totals['rejected']} of {seen} items were bad (> --max-bad {job.max_bad:g}){first}{retry}")
    sink.finalize(out_dir, records)
    for step in job.post_steps:
        step(out_dir, manifest)
    atomic_write_json(out_dir / MANIFEST, manifest)
    return manifest
