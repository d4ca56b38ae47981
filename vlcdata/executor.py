"""Work units -> workers (inline, local process pool, or Ray) -> sink, resumable by completion records.

A source describes its job as a list of `WorkUnit`s and one top-level `unit_fn(unit, writer)` that
reads (or simulates) the unit's episodes and hands them to `writer.add(...)`, or `writer.reject(...)`
for bad items. Each finished unit leaves a completion record; a rerun skips units whose record and
files are intact, so an interrupted run resumes without redoing or duplicating work.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from vlcdata.episode import Episode
from vlcdata.errors import UserError
from vlcdata.fsutil import atomic_write_json, cleanup_tmp
from vlcdata.manifest import MANIFEST, STATE_DIR, build_manifest
from vlcdata.sinks import Sink, UnitSink, make_sink

RUN_FILE = "run.json"
DONE_DIR = "done"


@dataclass(frozen=True)
class WorkUnit:
    """One independently restartable piece of a job (a TFRecord file, a variation dir, a task+seeds)."""

    index: int  # stable position in the job; names the unit's shards
    uid: str  # stable human-readable id
    payload: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable arguments for unit_fn


UnitFn = Callable[[WorkUnit, "UnitWriter"], None]


class UnitWriter:
    """What a unit function writes to: episodes to the sink, bad items to the reject list."""

    def __init__(self, unit: WorkUnit, sink_unit: UnitSink) -> None:
        self.unit = unit
        self._sink = sink_unit
        self.episodes: list[dict[str, Any]] = []
        self.rejected: list[dict[str, Any]] = []

    def add(self, episode: Episode) -> None:
        self._sink.write(episode)
        self.episodes.append(episode.summary())

    def reject(self, item: str, reason: str) -> None:
        self.rejected.append({"unit": self.unit.uid, "item": item, "reason": reason})


class RunFailed(Exception):
    """Units failed or too many items were bad; completed units stay and a rerun resumes."""


def _done_path(out_dir: Path, index: int) -> Path:
    return out_dir / STATE_DIR / DONE_DIR / f"{index:06d}.json"


def run_unit(unit: WorkUnit, unit_fn: UnitFn, sink: Sink, out_dir: Path) -> dict[str, Any]:
    """Run one unit and write its completion record (the record is written last)."""
    sink_unit = sink.open_unit(out_dir, unit.index)
    writer = UnitWriter(unit, sink_unit)
    try:
        unit_fn(unit, writer)
        files = sink_unit.commit()
    except BaseException:
        sink_unit.abort()
        raise
    record = {
        "index": unit.index,
        "uid": unit.uid,
        "payload": unit.payload,
        "files": files,
        "episodes": writer.episodes,
        "rejected": writer.rejected,
    }
    atomic_write_json(_done_path(out_dir, unit.index), record)
    return record


def _record_intact(out_dir: Path, record: dict[str, Any], unit: WorkUnit) -> bool:
    if record.get("uid") != unit.uid or record.get("payload") != unit.payload:
        return False
    for f in record["files"]:
        p = out_dir / f["file"]
        if not p.is_file() or p.stat().st_size != f["bytes"]:
            return False
    return True


def load_done(out_dir: Path, units: list[WorkUnit]) -> dict[int, dict[str, Any]]:
    """Completion records of units that need no rerun."""
    done = {}
    for unit in units:
        path = _done_path(out_dir, unit.index)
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
        probe = out_dir / STATE_DIR
        probe.mkdir(exist_ok=True)
        atomic_write_json(run_file, {"fingerprint": fingerprint})
    except PermissionError:
        raise UserError(f"--out {out_dir} is not writable") from None
    except OSError as exc:
        raise UserError(f"--out {out_dir}: {exc.strerror}") from None
    cleanup_tmp(out_dir)


def _progress(total: int, done: int, desc: str, quiet: bool) -> tqdm:
    return tqdm(total=total, initial=done, desc=desc, unit="unit", disable=quiet, dynamic_ncols=True)


def _update(bar: tqdm, record: dict[str, Any], counts: dict[str, int], t0: float) -> None:
    counts["episodes"] += len(record["episodes"])
    counts["rejected"] += len(record["rejected"])
    bar.update(1)
    rate = counts["episodes"] / max(time.perf_counter() - t0, 1e-9)
    bar.set_postfix(episodes=counts["episodes"], rejected=counts["rejected"], eps_per_s=f"{rate:.2f}")


def execute(
    units: list[WorkUnit],
    unit_fn: UnitFn,
    sink: Sink,
    out_dir: Path,
    *,
    workers: int = 1,
    engine: str = "local",
    ray_address: str | None = None,
    desc: str = "units",
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Run every unit not yet complete; returns all completion records in unit order.

    engine: "local" (process pool of `workers` spawned processes; workers=0 runs inline) or "ray".
    """
    out_dir = Path(out_dir)
    done = load_done(out_dir, units)
    todo = [u for u in units if u.index not in done]
    bar = _progress(len(units), len(done), desc, quiet)
    counts = {"episodes": 0, "rejected": 0}
    t0 = time.perf_counter()
    errors: list[str] = []
    if engine == "ray":
        from vlcdata.ray_engine import run_on_ray

        for rec_or_err in run_on_ray(todo, unit_fn, sink, out_dir, ray_address):
            if isinstance(rec_or_err, str):
                errors.append(rec_or_err)
            else:
                done[rec_or_err["index"]] = rec_or_err
                _update(bar, rec_or_err, counts, t0)
    elif engine != "local":
        raise UserError(f"unknown --engine {engine!r}; choose local or ray")
    elif workers <= 0:
        for unit in todo:
            record = run_unit(unit, unit_fn, sink, out_dir)
            done[unit.index] = record
            _update(bar, record, counts, t0)
    elif todo:
        ctx = mp.get_context("spawn")  # fork is unsafe with GL contexts, TF and tokenizers
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
            pending: dict[Future, WorkUnit] = {pool.submit(run_unit, u, unit_fn, sink, out_dir): u for u in todo}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    unit = pending.pop(fut)
                    try:
                        record = fut.result()
                    except Exception as exc:  # a unit crashed: keep the others, report, resumable
                        errors.append(f"{unit.uid}: {type(exc).__name__}: {exc}")
                        continue
                    done[unit.index] = record
                    _update(bar, record, counts, t0)
    bar.close()
    if errors:
        raise RunFailed(f"{len(errors)} of {len(units)} units failed (rerun to resume); first: {errors[0]}")
    return [done[u.index] for u in units]


@dataclass
class DatasetJob:
    """Everything a generate/ingest command hands to `write_dataset`."""

    out_dir: Path
    units: list[WorkUnit]
    unit_fn: UnitFn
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
    card: bool = True


def write_dataset(job: DatasetJob) -> dict[str, Any]:
    """Run a whole job: check OUT, run units, finalize the sink, write card, write the manifest last."""
    out_dir = Path(job.out_dir)
    prepare_out_dir(out_dir, job.fingerprint, job.overwrite)
    (out_dir / MANIFEST).unlink(missing_ok=True)  # a dataset being (re)written must not look complete
    sink = make_sink(job.storage, **job.sink_options)
    records = execute(job.units, job.unit_fn, sink, out_dir, workers=job.workers, engine=job.engine,
                      ray_address=job.ray_address, desc=job.desc, quiet=job.quiet)
    manifest = build_manifest(records, storage=job.storage, command=job.command,
                              config=job.fingerprint, frame_info=job.frame_info, sources=job.sources)
    totals = manifest["totals"]
    seen = totals["episodes"] + totals["rejected"]
    if seen and totals["rejected"] / seen > job.max_bad:
        raise RunFailed(f"{totals['rejected']} of {seen} items were bad (> --max-bad {job.max_bad:g}); "
                        f"first: {manifest['rejected'][0]['item']}: {manifest['rejected'][0]['reason']}")
    sink.finalize(out_dir, records)
    if job.card:
        from vlcdata.card import write_card

        write_card(out_dir, manifest)
    atomic_write_json(out_dir / MANIFEST, manifest)
    return manifest

