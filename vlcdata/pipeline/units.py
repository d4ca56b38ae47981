"""Work units, the writer a source fills, running one unit, and what a failed unit reports.

A job is a list of `WorkUnit`s planned by a `Source`. Running a unit (`run_unit`) opens the format's
per-unit sink, lets the source read the unit into a `UnitWriter` (episodes to `add`, bad items to
`reject`), commits the unit's files and writes its completion record last. The record is what a rerun
trusts to skip the unit and what the manifest is assembled from. Engines (`vlcdata.pipeline.engines`)
only decide where `run_unit` runs; sources only read. This module imports neither.

One item may take at most `item_seconds` (`vlcdata.core.limits`): the writer arms a timer between items
(never while the sink writes), and an item past it raises `ItemTimeout`, a `DataError`, inside the
source, which rejects that item like any other bad one; a source that cannot go on after it ends the unit
there, the rest of the unit listed as rejected. The timer interrupts Python code only (SIGALRM, main
thread); a C call that never returns is out of its reach.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from vlcdata.core import limits as limits_mod
from vlcdata.core.episode import Episode
from vlcdata.core.errors import DataError
from vlcdata.core.fsutil import atomic_write_json
from vlcdata.formats.base import STATE_DIR, Sink, UnitSink  # noqa: F401 - STATE_DIR: OUT/.vlcdata, the run's state

DONE_DIR = "done"

UnitRecord = dict[str, Any]  # {index, uid, payload, files, episodes, rejected[, watch]}: .vlcdata/done/NNNNNN.json


@dataclass(frozen=True)
class WorkUnit:
    """One independently restartable piece of a job (a TFRecord file, a variation dir, a task+seeds)."""

    index: int  # stable position in the job; names the unit's shards
    uid: str  # stable human-readable id
    payload: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable: everything read_unit needs


class ItemTimeout(DataError):
    """One item took longer than `item_seconds`; raised inside the source, where it rejects that item."""


class _ItemTimer:
    """SIGALRM `seconds` after the last `restart()`; inert off the main thread or with seconds <= 0."""

    def __init__(self, seconds: float) -> None:
        self.seconds = float(seconds)
        self.active = (self.seconds > 0 and hasattr(signal, "setitimer")
                       and threading.current_thread() is threading.main_thread())
        self._previous: Any = None
        self._outer: tuple[float, float] = (0.0, 0.0)
        self._entered = 0.0

    def _fire(self, signum: int, frame: Any) -> None:
        raise ItemTimeout(f"took longer than {self.seconds:g} s (limit item_seconds)")

    def __enter__(self) -> _ItemTimer:
        if self.active:
            self._previous = signal.signal(signal.SIGALRM, self._fire)
            self._outer = signal.setitimer(signal.ITIMER_REAL, self.seconds)  # e.g. pytest-timeout's alarm
            self._entered = time.monotonic()
        return self

    def restart(self) -> None:
        if self.active:
            signal.setitimer(signal.ITIMER_REAL, self.seconds)

    def stop(self) -> None:
        if self.active:
            signal.setitimer(signal.ITIMER_REAL, 0)

    def __exit__(self, *exc: Any) -> None:
        if self.active:
            self.stop()
            signal.signal(signal.SIGALRM, self._previous if self._previous is not None else signal.SIG_DFL)
            delay, interval = self._outer
            if delay > 0:  # give an outer alarm back what is left of it
                signal.setitimer(signal.ITIMER_REAL, max(delay - (time.monotonic() - self._entered), 1e-3), interval)


class UnitWriter:
    """What a source writes one unit to: episodes to the sink, bad items to the reject list.

    An episode the sink refuses (a DataError: e.g. a name that is not safe) is rejected, not a crash;
    a sink raises DataError only before it has written anything of that episode."""

    def __init__(self, unit: WorkUnit, sink_unit: UnitSink, timer: _ItemTimer | None = None) -> None:
        self.unit = unit
        self._sink = sink_unit
        self._timer = timer or _ItemTimer(0)
        self.episodes: list[dict[str, Any]] = []
        self.rejected: list[dict[str, Any]] = []
        self.watch: dict[str, list[int] | None] = {}  # source path -> file_signature, for rejected items

    def add(self, episode: Episode) -> None:
        self._timer.stop()  # never interrupt the sink mid-write
        try:
            self._sink.write(episode)
        except DataError as exc:
            self.rejected.append({"unit": self.unit.uid, "item": episode.key, "reason": str(exc)})
        else:
            self.episodes.append(episode.summary())
        self._timer.restart()

    def reject(self, item: str, reason: str, watch: Sequence[Path | str] = (), **tags: Any) -> None:
        """A bad item, skipped; `tags` (e.g. dataset=...) go into the manifest's entry for it. `watch`: the
        source files the item was read from; a rerun runs the unit again once one of them changes (a video
        restored by `git lfs pull`), instead of repeating the cached rejection."""
        self._timer.stop()
        self.rejected.append({"unit": self.unit.uid, "item": item, "reason": reason, **tags})
        for path in watch:
            self.watch[str(path)] = file_signature(path)
        self._timer.restart()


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
    errno: int | None = None  # for an OSError (ENOSPC: the disk is full)

    def __str__(self) -> str:
        return f"{self.uid}: {self.error}"


def file_signature(path: Path | str) -> list[int] | None:
    """[size, mtime_ns] of a source file (None: missing), what a rerun compares to retry a rejected item."""
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def done_path(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / STATE_DIR / DONE_DIR / f"{index:06d}.json"


def run_unit(unit: WorkUnit, source: Source, sink: Sink, out_dir: Path,
             limits: limits_mod.Limits | None = None) -> UnitRecord:
    """Run one unit within `limits` and write its completion record (the record is written last)."""
    with limits_mod.use(limits) as lim:
        sink_unit = sink.open_unit(out_dir, unit.index)
        try:
            with _ItemTimer(lim.item_seconds) as timer:
                writer = UnitWriter(unit, sink_unit, timer)
                try:
                    source.read_unit(unit, writer)
                except ItemTimeout as exc:  # the source could not go on past a slow item: end the unit here
                    writer.rejected.append({"unit": unit.uid, "item": f"{unit.uid} (rest of the unit)",
                                            "reason": str(exc)})
                except MemoryError:  # an item asked for more than the worker may have (worker_memory)
                    writer.rejected.append({"unit": unit.uid, "item": f"{unit.uid} (rest of the unit)",
                                            "reason": "out of memory (limit worker_memory)"})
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
        **({"watch": writer.watch} if writer.watch else {}),
    }
    atomic_write_json(done_path(out_dir, unit.index), record)
    return record


@dataclass(frozen=True)
class UnitTask:
    """What every engine runs for each unit: picklable, so it crosses to pool workers and Ray tasks."""

    source: Source
    sink: Sink
    out_dir: Path
    limits: limits_mod.Limits | None = None  # None: the defaults (or what the calling process installed)

    def __call__(self, unit: WorkUnit) -> UnitRecord:
        return run_unit(unit, self.source, self.sink, self.out_dir, self.limits)

    def crashed(self, unit: WorkUnit, reason: str) -> UnitRecord:
        """The record of a unit whose reading kills its process (run by the engine in its own process, reading
        nothing): no episode, one rejected item with the reason, so the run completes and a rerun skips it."""
        return run_unit(unit, _Unreadable(reason), self.sink, self.out_dir, self.limits)


@dataclass(frozen=True)
class _Unreadable:
    """The source of a crashed unit: nothing is read, the whole unit is one rejected item."""

    reason: str
    name: str = "unreadable"

    def plan(self) -> list[WorkUnit]:
        return []

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        writer.reject(f"{unit.uid} (whole unit)", self.reason)


class UnitFn(Protocol):
    """What every engine runs for each unit (a `UnitTask`)."""

    def __call__(self, unit: WorkUnit) -> UnitRecord: ...


def failure(unit: WorkUnit, exc: BaseException) -> UnitFailure:
    """What an engine reports for a unit that raised `exc`."""
    return UnitFailure(unit.index, unit.uid, f"{type(exc).__name__}: {exc}",
                       exc.errno if isinstance(exc, OSError) else None)
