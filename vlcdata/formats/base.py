"""What every storage format provides: a sink that writes episodes, and stored episodes read back.

A sink is a factory of per-work-unit writers plus a `finalize` step run once after all units:

    sink.open_unit(out_dir, unit_index) -> UnitSink   # .write(ep), .commit() -> files, .abort()
    sink.finalize(out_dir, records)                    # e.g. LeRobot merges its per-unit metadata

`commit()` returns one dict per file it wrote: {file, split, sha256, bytes, episodes}. Sinks only write,
atomically; the manifest (written by the pipeline) lists the files.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vlcdata.core.episode import Episode
from vlcdata.core.fsutil import sha256_file


class UnitSink(Protocol):
    def write(self, episode: Episode) -> None: ...
    def commit(self) -> list[dict[str, Any]]: ...
    def abort(self) -> None: ...


class Sink(Protocol):
    name: str

    def open_unit(self, out_dir: Path, unit_index: int) -> UnitSink: ...
    def finalize(self, out_dir: Path, records: list[dict[str, Any]]) -> None: ...


class StoredEpisode(Protocol):
    """An episode as a format stores it: metadata (the fields of `Episode.metadata()`) and frames decoded
    only when asked for. Validate, the card, the scorer and the evaluators read every format through it."""

    meta: dict[str, Any]

    @property
    def key(self) -> str: ...

    @property
    def num_frames(self) -> int: ...

    def frames(self, positions: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """uint8 N x H x W x 3 at these stored positions (all if None)."""
        ...


DATASET_FILES = {"manifest.json", "README.md", "contact_sheet.png"}  # every format writes these beside its files
STATE_DIR = ".vlcdata"  # the pipeline's state (fingerprint, completion records, staging): not dataset files


def unlisted_files(directory: Path, listed: set[str], known: set[str] = DATASET_FILES) -> list[str]:
    """Files in the dataset directory that neither the manifest lists nor the dataset writes beside them."""
    problems = []
    for p in sorted(Path(directory).rglob("*")):
        rel = p.relative_to(directory).as_posix()
        if rel.split("/")[0] == STATE_DIR or rel in listed or rel in known or (p.is_dir() and not p.is_symlink()):
            continue
        kind = "a stray shard" if p.name.endswith(".tar") else "a file"
        problems.append(f"{rel}: {kind} the manifest does not list (readers that glob the directory would take it)")
    return problems


def file_problems(directory: Path, entry: dict[str, Any]) -> list[str]:
    """A manifest file entry against the disk: missing, or its size and checksum differ (both reported)."""
    path = Path(directory) / entry["file"]
    if not path.is_file():
        return [f"{entry['file']}: missing"]
    problems = []
    if path.stat().st_size != entry["bytes"]:
        problems.append(f"{entry['file']}: {path.stat().st_size} bytes, manifest says {entry['bytes']}")
    if sha256_file(path) != entry["sha256"]:
        problems.append(f"{entry['file']}: sha256 mismatch (corrupted or modified)")
    return problems
