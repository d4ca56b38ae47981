"""What a LeRobot dataset's per-frame columns say about each episode: its task and whether it succeeds.

LeRobot's own reader takes each frame's task from its `task_index` (into meta/tasks.*), not from the
episode tables, so a caption follows the frames: the most frequent task among an episode's frames first.
Where the episode tables (meta/episodes/*.parquet, meta/episodes.jsonl) name another instruction, the
frames win and the reader counts the disagreement, because datasets converted by hand carry both and they
drift apart.

Per-frame success (`next.success`, `success`, `is_success`) decides only where info.json's features declare
it (never true in an episode: a failure). A column the data files carry without declaring it is not part
of the dataset's schema and is ignored: the episodes count as successes (recorders write an all-False
`next.success` before any success detector exists). It is reported, with how many episodes it would have
made failures, so the user can declare it.

Read a data file at a time, on first use (v3.0: a few files holding all episodes; v2.x: one small file per
episode), or all up front (`FrameFacts.scan_all`) for the dataset-wide checks before a run.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vlcdata.core.errors import DataError, UserError
from vlcdata.formats.lerobot import layout as fmt
from vlcdata.formats.lerobot import metadata as meta_io

SUCCESS_FRAME_FIELDS = ("next.success", "success", "is_success")


def read_tasks_table(root: Path) -> dict[int, str]:
    """task_index -> task string from meta/tasks.parquet (v3.0: the string is the pandas index, or a `task`
    column; LeRobot's reader takes row `task_index` by position, `tasks.iloc[task_index]`, so do we) or
    meta/tasks.jsonl (v2.x: by its `task_index` field); empty when neither is readable."""
    path = Path(root) / fmt.TASKS
    if path.is_file():
        try:
            rows = pq.read_table(path).to_pylist()
        except (pa.ArrowException, OSError):
            rows = []
        out = {}
        for position, r in enumerate(rows):
            texts = {k: v for k, v in r.items() if k != "task_index" and isinstance(v, str)}
            name = texts.get("task", texts.get("__index_level_0__"))
            if name is None and len(texts) == 1:  # hand-made tables: one text column of another name
                name = next(iter(texts.values()))
            if isinstance(name, str):
                out[position] = name
        if out:
            return out
    if (Path(root) / "meta/tasks.jsonl").is_file():
        try:
            rows = meta_io.read_jsonl(Path(root) / "meta/tasks.jsonl")
        except UserError:
            return {}
        return {r["task_index"]: str(r.get("task", "")) for r in rows if isinstance(r.get("task_index"), int)}
    return {}


class FrameFacts:
    """Per episode, read a data file at a time and kept: the task strings of its frames (most frequent
    first), whether a frame succeeds by the declared per-frame success column, and the same for a success
    column the data files carry but info.json does not declare (`undeclared`, reported, never used).

    `episode_tasks(i)` / `episode_success(i)` read episode i's data file on first use (a v3.0 file: all the
    episodes it holds); `scan_all()` reads every file, for the dataset-wide checks before a run. An episode
    whose file is missing or unreadable has no entry: its own read rejects it with the reason."""

    def __init__(self, root: Path, info: dict[str, Any], n: int, data_file: Callable[[int], Path], v3: bool) -> None:
        self.root, self.n, self.v3, self._data_file = Path(root), n, v3, data_file
        self.declared = next((f for f in SUCCESS_FRAME_FIELDS if f in info.get("features", {})), None)
        self.tasks: dict[int, list[str]] = {}
        self.success: dict[int, bool] = {}
        self.undeclared: dict[int, bool] = {}
        self.undeclared_column: str | None = None
        self._names: dict[int, str] | None = None
        self._files: dict[Path, list[int]] | None = None
        self._read_files: set[Path] = set()

    def _path(self, i: int) -> Path | None:
        try:
            return self._data_file(i)
        except (DataError, KeyError, TypeError, IndexError):
            return None

    def _episodes_of(self, path: Path, i: int) -> list[int]:
        if not self.v3:
            return [i]
        if self._files is None:  # v3.0: which episodes each data file holds (rendering names only)
            self._files = {}
            for j in range(self.n):
                p = self._path(j)
                if p is not None:
                    self._files.setdefault(p, []).append(j)
        return self._files.get(path, [i])

    def _read(self, i: int) -> None:
        path = self._path(i)
        if path is None or path in self._read_files:
            return
        self._read_files.add(path)
        episodes = self._episodes_of(path, i)
        try:
            pf = pq.ParquetFile(path)
            names = pf.schema_arrow.names
            extra = self.declared if self.declared in names else None if self.declared else \
                next((f for f in SUCCESS_FRAME_FIELDS if f in names), None)
            wanted = [c for c in ("episode_index", "task_index", extra) if c and c in names]
            if self.v3 and "episode_index" not in wanted:
                return
            table = pf.read(columns=wanted)
            if "task_index" in wanted:
                if self._names is None:
                    self._names = read_tasks_table(self.root)
                for e, counts in _per_episode(table, "task_index", episodes, self.v3,
                                              lambda v: Counter(v.tolist())).items():
                    ordered = [self._names[t] for t, _ in sorted(counts.items(), key=lambda kv: -kv[1])
                               if t in self._names]
                    if ordered:
                        self.tasks[e] = ordered
            if extra:
                flags = _per_episode(table, extra, episodes, self.v3, lambda v: bool(np.any(v.astype(bool))))
                if self.declared:
                    self.success.update(flags)
                else:
                    self.undeclared_column = extra
                    self.undeclared.update(flags)
        except (pa.ArrowException, OSError, ValueError, TypeError):  # unreadable, nulls: read (and rejected) later
            return

    def episode_tasks(self, i: int) -> list[str]:
        self._read(i)
        return self.tasks.get(i, [])

    def episode_success(self, i: int) -> bool | None:
        """By the declared per-frame column (None: no such column, or episode i's file could not be read)."""
        if self.declared is None:
            return None
        self._read(i)
        return self.success.get(i)

    def scan_all(self) -> None:
        for i in range(self.n):
            self._read(i)


def _per_episode(table: pa.Table, column: str, episodes: list[int], v3: bool,
                 reduce: Callable[[np.ndarray], Any]) -> dict[int, Any]:
    """{episode: reduce(its values of `column`)}; v2.x files hold one episode, v3.0 files several (rows of
    v3.0 episode tables are episodes 0..N-1, so a row's number is its episode_index)."""
    values = np.asarray(table.column(column).to_numpy(zero_copy_only=False))
    if not v3:
        return {episodes[0]: reduce(values)} if len(values) else {}
    ep = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False))
    order = np.argsort(ep, kind="stable")  # group rows by episode once (frame order kept within each)
    ep, values = ep[order], values[order]
    out = {}
    for e in episodes:
        lo, hi = np.searchsorted(ep, e, side="left"), np.searchsorted(ep, e, side="right")
        if hi > lo:
            out[e] = reduce(values[lo:hi])
    return out
