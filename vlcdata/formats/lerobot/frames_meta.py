"""What a LeRobot dataset's per-frame columns say about each episode: its task and whether it succeeds.

LeRobot's own reader takes each frame's task from its `task_index` (into meta/tasks.*), not from the
episode tables, so a caption follows the frames: the most frequent task among an episode's frames first.
Where the episode tables (meta/episodes/*.parquet, meta/episodes.jsonl) name another instruction, the
frames win and the disagreement is counted (`FrameScan.disagreements`), because datasets converted by
hand carry both and they drift apart.

Per-frame success (`next.success`, `success`, `is_success`): declared in info.json features, it decides as
before (never true in an episode: a failure). Present in the data files but not declared, it is used only
when it is true somewhere in the dataset; a column that is False on every frame of every episode is a
placeholder (recorders write it before any success detector exists) and is ignored: the episodes count as
successes. Either way the choice is one note for the summary and the card.

One pass over the data files' small columns at open time (v3.0: a few files holding all episodes; v2.x:
one small file per episode); an episode whose file is missing or unreadable has no scan entry, and its
own read rejects it later with the reason.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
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
    """task_index -> task string from meta/tasks.parquet (v3.0: the string is the pandas index or a `task`
    column) or meta/tasks.jsonl (v2.x); empty when neither is readable."""
    path = Path(root) / fmt.TASKS
    if path.is_file():
        try:
            rows = pq.read_table(path).to_pylist()
        except (pa.ArrowException, OSError):
            rows = []
        out = {}
        for r in rows:
            texts = {k: v for k, v in r.items() if k != "task_index" and isinstance(v, str)}
            name = texts.get("task", texts.get("__index_level_0__"))
            if name is None and len(texts) == 1:  # hand-made tables: one text column of another name
                name = next(iter(texts.values()))
            if isinstance(r.get("task_index"), int) and isinstance(name, str):
                out[r["task_index"]] = name
        if out:
            return out
    if (Path(root) / "meta/tasks.jsonl").is_file():
        try:
            rows = meta_io.read_jsonl(Path(root) / "meta/tasks.jsonl")
        except UserError:
            return {}
        return {r["task_index"]: str(r.get("task", "")) for r in rows if isinstance(r.get("task_index"), int)}
    return {}


@dataclass
class FrameScan:
    """Per episode: task strings of its frames (most frequent first) and whether a frame succeeds (absent:
    not read; the episode's own read decides or rejects it)."""

    tasks: dict[int, list[str]] = field(default_factory=dict)
    success: dict[int, bool] = field(default_factory=dict)
    success_column: str | None = None
    success_declared: bool = False
    success_used: bool = False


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


def scan(root: Path, info: dict[str, Any], n: int, data_file: Callable[[int], Path], v3: bool) -> FrameScan:
    """Read `task_index` and the per-frame success column of every episode's data (see the module doc)."""
    declared = next((f for f in SUCCESS_FRAME_FIELDS if f in info.get("features", {})), None)
    by_file: dict[Path, list[int]] = {}
    for i in range(n):
        try:
            path = data_file(i)
        except (DataError, KeyError, TypeError):
            continue
        if path.is_file():
            by_file.setdefault(path, []).append(i)
    task_counts: dict[int, Counter] = {}
    success: dict[int, bool] = {}
    column = declared
    for path, episodes in by_file.items():
        try:
            names = pq.read_schema(path).names
            col = declared if declared in names else None if declared else \
                next((f for f in SUCCESS_FRAME_FIELDS if f in names), None)
            column = column or col
            wanted = [c for c in ("episode_index", "task_index", col) if c and c in names]
            if v3 and "episode_index" not in wanted:
                continue
            table = pq.read_table(path, columns=wanted)
            if "task_index" in wanted:
                task_counts.update(_per_episode(table, "task_index", episodes, v3, lambda v: Counter(v.tolist())))
            if col:
                success.update(_per_episode(table, col, episodes, v3, lambda v: bool(np.any(v.astype(bool)))))
        except (pa.ArrowException, OSError, ValueError, TypeError):  # unreadable, nulls: no entry, read later
            continue
    names_of = read_tasks_table(root)
    result = FrameScan(success_column=column, success_declared=declared is not None)
    for i, counts in task_counts.items():
        ordered = [names_of[t] for t, _ in sorted(counts.items(), key=lambda kv: -kv[1]) if t in names_of]
        if ordered:
            result.tasks[i] = ordered
    if column is not None and (declared is not None or any(success.values())):
        result.success, result.success_used = success, True
    return result
