"""Sinks write Episodes to disk in one format; each only writes, atomically.

A sink is a factory of per-work-unit writers plus a `finalize` step run once after all units:

    sink.open_unit(out_dir, unit_index) -> UnitSink   # .write(ep), .commit() -> files, .abort()
    sink.finalize(out_dir, records)                    # e.g. LeRobot merges its per-unit metadata

`commit()` returns one dict per file it wrote: {file, split, sha256, bytes, episodes}.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from vlcdata.episode import Episode

FORMATS = ("webdataset", "lerobot")


class UnitSink(Protocol):
    def write(self, episode: Episode) -> None: ...
    def commit(self) -> list[dict[str, Any]]: ...
    def abort(self) -> None: ...


class Sink(Protocol):
    name: str

    def open_unit(self, out_dir: Path, unit_index: int) -> UnitSink: ...
    def finalize(self, out_dir: Path, records: list[dict[str, Any]]) -> None: ...


def make_sink(fmt: str, **options: Any) -> Sink:
    """The sink for an output format name (`webdataset` or `lerobot`)."""
    if fmt == "webdataset":
        from vlcdata.sinks.webdataset import WebDatasetSink

        return WebDatasetSink(**options)
    if fmt == "lerobot":
        from vlcdata.lerobot.writer import LeRobotSink

        return LeRobotSink(**options)
    raise ValueError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
