"""Work units, the writer a source fills, running one unit, and what a failed unit reports.

A job is a list of `WorkUnit`s planned by a `Source`. Running a unit (`run_unit`) opens the format's
per-unit sink, lets the source read the unit into a `UnitWriter` (episodes to `add`, bad items to
`reject`), commits the unit's files and writes its completion record last. The record is what a rerun
trusts to skip the unit and what the manifest is assembled from. Engines (`vlcdata.pipeline.engines`)
only decide where `run_unit` runs; sources only read. This module imports neither.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from vlcdata.core.episode import Episode
from vlcdata.core.fsutil import atomic_write_json
from vlcdata.formats.base import Sink, UnitSink

STATE_DIR = ".vlcdata"  # OUT/.vlcdata: the run's fingerprint and the units' completion records
DONE_DIR = "done"

UnitRecord = dict[str, Any]  # {index, uid, payload, files, episodes, rejected}: OUT/.vlcdata/done/NNNNNN.json


@dataclass(frozen=True)
class WorkUnit:
    """One independently restartable piece of a job (a TFRecord file, a variation dir, a task+seeds)."""

    index: int  # stable position in the job; names the unit's shards
    uid: str  # stable human-readable id
    payload: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable: everything read_unit needs


class UnitWriter:
    """What a source writes one unit to: episodes to the sink, bad items to the reject list."""

    def __init__(self, unit: WorkUnit, sink_unit: UnitSink) -> None:
        self.unit = unit
        self._sink = sink_unit
        self.episodes: list[dict[str, Any]] = []
        self.rejected: list[dict[str, Any]] = []

    def add(self, episode: Episode) -> None:
        self._sink.write(episode)
        self.episodes.append(episode.summary())

    def reject(self, item: str, reason: str, **tags: Any) -> None:
        """A bad item, skipped; `tags` (e.g. dataset=...) go into the manifest's entry for it."""
        self.rejected.append({"unit": self.unit.uid, "item": item, "reason": reason, **tags})


class Source(Protocol):
    """Where episodes come from. `plan()` lists the job's units (cheap: no episode is read);
    `read_unit(unit, writer)` reads (or simulates) one unit into the writer. A source instance is
    pickled to every worker, so it holds options, never open files; everything a unit needs is in its
    payload, which is also what a rerun compares to decide the unit is done."""

    name: str

    def plan(self) -> list[WorkUnit]: ...

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None: ...


@dataclass(frozen=True)
class UnitFailure:
    """A unit that raised: the others go on, the run then fails and a rerun resumes."""

    index: int
    uid: str
    error: str  # "ExceptionType: message"

    def __str__(self) -> str:
        return f"{self.uid}: {self.error}"


def done_path(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / STATE_DIR / DONE_DIR / f"{index:06d}.json"


def run_unit(unit: WorkUnit, source: Source, sink: Sink, out_dir: Path) -> UnitRecord:
    """Run one unit and write its completion record (the record is written last)."""
    sink_unit = sink.open_unit(out_dir, unit.index)
    writer = UnitWriter(unit, sink_unit)
    try:
        source.read_unit(unit, writer)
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
    atomic_write_json(done_path(out_dir, unit.index), record)
    return record


@dataclass(frozen=True)
class UnitTask:
    """What every engine runs for each unit: picklable, so it crosses to pool workers and Ray tasks."""

    source: Source
    sink: Sink
    out_dir: Path

    def __call__(self, unit: WorkUnit) -> UnitRecord:
        return run_unit(unit, self.source, self.sink, self.out_dir)
