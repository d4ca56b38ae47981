"""A LeRobot dataset's metadata, read defensively: info.json, the episode tables, the path templates.

Datasets in the wild carry defects: zero-byte or truncated JSON, a float fps, `splits` that disagree with
the episode count, templates that point anywhere. A defect of the dataset as a whole is one `UserError`
line naming the file (a rerun would only repeat it); a defect of one episode is a `DataError`, so that
episode is rejected with its reason. Nothing here raises a bare KeyError/JSONDecodeError/ValueError.

Path templates (`data_path`, `video_path`) are parsed, not trusted: only the known placeholders, with
plain integer widths (`{episode_index:06d}`), no attribute or index access, no conversions; the template
and every path rendered from it must stay under the dataset root (no absolute path, no `..`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from string import Formatter
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from vlcdata.core import lfs, limits, safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.formats.lerobot import guard
from vlcdata.formats.lerobot import layout as fmt

V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
# placeholders each template may use, and those it must use, per layout
TEMPLATE_FIELDS = {
    ("data_path", 3): (("chunk_index", "file_index"), ()),
    ("video_path", 3): (("video_key", "chunk_index", "file_index"), ("video_key",)),
    ("data_path", 2): (("episode_chunk", "episode_index"), ("episode_index",)),
    ("video_path", 2): (("episode_chunk", "video_key", "episode_index"), ("video_key", "episode_index")),
}
# other names projects write for a placeholder (e.g. `{chunk_index}` in a v2.1 template, where LeRobot
# names it `{episode_chunk}`): unambiguous, so read as the name they stand for
ALIASES = {2: {"chunk_index": "episode_chunk"}, 3: {"episode_chunk": "chunk_index"}}
DEFAULT_TEMPLATES = {("data_path", 3): fmt.DATA_PATH, ("video_path", 3): fmt.VIDEO_PATH,
                     ("data_path", 2): V2_DATA_PATH, ("video_path", 2): V2_VIDEO_PATH}
_INT_SPEC = re.compile(r"(0?[1-9][0-9]?)?d?")  # '', 'd', '3d', '03d', '06d'


def _worded(exc: DataError) -> str:
    """safejson's message in this module's words ("not valid JSON"), which users and tests know."""
    return str(exc).replace(": invalid JSON (", ": not valid JSON (", 1)


def read_json(path: Path) -> Any:
    """A JSON file's value; UserError (one line) when it is missing, empty or not JSON."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: unreadable ({type(exc).__name__})") from None
    if not text.strip():
        raise UserError(f"{path}: empty file (not JSON)")
    try:
        return safejson.loads(text, str(path))  # bounded: depth, number length, size (untrusted metadata)
    except DataError as exc:
        _raise_if_pointer(path)
        raise UserError(_worded(exc)) from None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """One JSON object per line; UserError naming the line for the first bad one (or an empty file)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: unreadable ({type(exc).__name__})") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = safejson.loads(line, f"{path} line {n}")
        except DataError as exc:
            _raise_if_pointer(path)
            raise UserError(_worded(exc)) from None
        if len(rows) >= limits.current().episodes_listed:
            raise UserError(f"{path}: more than {len(rows)} lines, over the limit episodes_listed")
        if not isinstance(row, dict):
            raise UserError(f"{path} line {n}: not a JSON object")
        rows.append(row)
    if not rows:
        raise UserError(f"{path}: empty file (no JSON lines)")
    return rows


def _raise_if_pointer(path: Path) -> None:
    """A dataset-wide file that is a Git LFS pointer: say so (the JSON/parquet error would mislead)."""
    hint = lfs.pointer_hint(path)
    if hint:
        raise UserError(hint)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json, with the fields the reader relies on checked (UserError naming the defect)."""
    path = Path(root) / fmt.INFO
    info = read_json(path)
    if not isinstance(info, dict):
        raise UserError(f"{path}: not a JSON object")
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
        raise UserError(f"{path}: fps must be a positive number, got {fps!r}")
    features = info.get("features")
    if not isinstance(features, dict) or not all(isinstance(v, dict) for v in features.values()):
        raise UserError(f"{path}: `features` must map feature names to objects")
    chunks = info.get("chunks_size", fmt.CHUNKS_SIZE)
    if not _is_int(chunks) or chunks < 1:
        raise UserError(f"{path}: chunks_size must be a positive integer, got {chunks!r}")
    if not isinstance(info.get("splits") or {}, dict):
        raise UserError(f"{path}: `splits` must be an object such as {{\"train\": \"0:50\"}}")
    return info


def _inside(rel: str) -> bool:
    """A relative POSIX path that stays under its root (lexically: HF cache snapshots are symlinks)."""
    return bool(rel) and not rel.startswith(("/", "~")) and "\\" not in rel and "\0" not in rel \
        and ":" not in rel.split("/", 1)[0] and ".." not in rel.split("/")


@dataclass(frozen=True)
class PathTemplate:
    """A checked `data_path` / `video_path` template; `render` fills it and re-checks the result."""

    template: str
    names: tuple[str, ...]
    aliases: tuple[tuple[str, str], ...] = ()  # (name in the template, the value it renders)

    @classmethod
    def parse(cls, info: dict[str, Any], key: str, major: int, where: str) -> PathTemplate:
        template = info.get(key) or DEFAULT_TEMPLATES[(key, major)]
        allowed, required = TEMPLATE_FIELDS[(key, major)]
        label = f"{where}: {key} {template!r}"
        if not isinstance(template, str):
            raise UserError(f"{where}: {key} must be a string, got {template!r}")
        try:
            parts = list(Formatter().parse(template))
        except ValueError as exc:
            raise UserError(f"{label}: {exc}") from None
        names = []
        for _, name, spec, conversion in parts:
            if name is None:
                continue
            if name in ALIASES[major] and ALIASES[major][name] in allowed:
                name = ALIASES[major][name]
            if name not in allowed:
                raise UserError(f"{label}: placeholder {{{name}}} is not one of "
                                + ", ".join(f"{{{a}}}" for a in allowed))
            if conversion is not None or (spec and (name == "video_key" or not _INT_SPEC.fullmatch(spec))):
                raise UserError(f"{label}: {{{name}}} may only carry an integer width such as :03d")
            names.append(name)
        missing = [r for r in required if r not in names]
        if missing:
            raise UserError(f"{label}: lacks {', '.join(f'{{{m}}}' for m in missing)}")
        if not _inside(re.sub(r"\{[^}]*\}", "x", template)):
            raise UserError(f"{label}: must be a relative path under the dataset root")
        used = {n for _, n, _, _ in parts if n is not None}
        aliases = tuple((a, v) for a, v in ALIASES[major].items() if a in used and v in allowed)
        return cls(template, tuple(names), aliases)

    def render(self, **values: Any) -> str:
        """The relative path for these values (DataError for a value that is not a plain index/name)."""
        for name in self.names:
            v = values[name]
            if name == "video_key" and not isinstance(v, str):
                raise DataError(f"video key {v!r} is not a string")
            if name != "video_key" and (not _is_int(v) or v < 0):
                raise DataError(f"{name} {v!r} is not a non-negative integer")
        rel = self.template.format(**{n: values[n] for n in self.names},
                                   **{a: values[v] for a, v in self.aliases})
        if not _inside(rel):
            raise DataError(f"path {rel!r} is not under the dataset root")
        return rel


def load_episodes_v2(root: Path) -> list[dict[str, Any]]:
    """meta/episodes.jsonl rows sorted by episode_index (each with `episode_index`, `length`, `tasks`)."""
    path = Path(root) / "meta/episodes.jsonl"
    if not path.is_file():
        raise UserError(f"{root}: no meta/episodes.jsonl")
    rows = read_jsonl(path)
    tasks: dict[int, str] | None = None
    for n, r in enumerate(rows, 1):
        if not _is_int(r.get("episode_index")) or r["episode_index"] < 0:
            raise UserError(f"{path} line {n}: episode_index {r.get('episode_index')!r} is not an index")
        if not _is_int(r.get("length")) or r["length"] < 0:
            raise UserError(f"{path} line {n}: length {r.get('length')!r} is not a frame count")
        if "tasks" not in r and "task_index" in r:
            if tasks is None:
                tasks = _tasks_v2(Path(root))
            r["tasks"] = [tasks[r["task_index"]]] if r["task_index"] in tasks else []
        r["tasks"] = _task_list(r.get("tasks"), f"{path} line {n}")
    rows.sort(key=lambda r: r["episode_index"])
    seen = [r["episode_index"] for r in rows]
    if len(set(seen)) != len(seen):
        raise UserError(f"{path}: episode_index values repeat")
    return rows


def _tasks_v2(root: Path) -> dict[int, str]:
    path = root / "meta/tasks.jsonl"
    if not path.is_file():
        raise UserError(f"{root}: episodes name task_index values but meta/tasks.jsonl is missing")
    return {t["task_index"]: str(t.get("task", "")) for t in read_jsonl(path) if _is_int(t.get("task_index"))}


def _task_list(value: Any, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if not isinstance(value, list) or not all(isinstance(t, str) for t in value):
        raise UserError(f"{where}: tasks {value!r} is not a list of strings")
    return list(value)


def load_episodes_v3(root: Path) -> list[dict[str, Any]]:
    """meta/episodes/chunk-*/file-*.parquet rows, which must be episodes 0..N-1 in order (the real reader
    looks episodes up by row)."""
    paths = sorted((Path(root) / fmt.EPISODES_DIR).glob("*/*.parquet"))
    if not paths:
        raise UserError(f"{root}: no {fmt.EPISODES_DIR}/chunk-*/file-*.parquet")
    rows: list[dict[str, Any]] = []
    listed = 0
    for p in paths:
        try:
            listed += guard.parquet_rows(p)  # footer only: a 46 kB file can declare 10^7 rows
        except DataError as exc:
            raise UserError(str(exc)) from None
        if listed > limits.current().episodes_listed:
            raise UserError(f"{root}: episodes parquet files list {listed} episodes, over the limit episodes_listed="
                            f"{limits.current().episodes_listed}")
        try:
            schema = pq.read_schema(p)
            cols = [c for c in schema.names if not c.startswith("stats/")]
            rows.extend(pq.read_table(p, columns=cols).to_pylist())
        except (pa.ArrowException, OSError) as exc:
            _raise_if_pointer(p)
            raise UserError(f"{p}: unreadable parquet ({type(exc).__name__})") from None
    for i, r in enumerate(rows):
        if r.get("episode_index", i) != i:
            raise UserError(f"{root}: episodes parquet row {i} holds episode {r.get('episode_index')!r} "
                            "(rows must be episodes 0..N-1 in order)")
        if not _is_int(r.get("length")) or r["length"] < 0:
            raise UserError(f"{root}: episodes parquet row {i}: length {r.get('length')!r} is not a frame count")
        r["episode_index"] = i
        r["tasks"] = _task_list(r.get("tasks"), f"{root}: episodes parquet row {i}")
    return rows
