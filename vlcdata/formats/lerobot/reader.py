"""Random access to the episodes of a LeRobot dataset (v3.0, and v2.0/v2.1), decoding only the frames asked for.

`LeRobotEpisodes(root)` reads this project's LeRobot output (its `vlc/*` per-episode columns restore
every Episode field) and real LeRobot datasets (the task string becomes the caption; episodes are failures
only where the dataset says so: a per-episode `success`/`is_success` field, or a per-frame
`next.success`/`success`/`is_success` declared in info.json and never true in the episode). The caption
is the task of the frames' `task_index`, as LeRobot's reader has it (`frames_meta`); the command's open
(`check=True`) compares it with the episode tables and fills `notes` / `disagreements`.

Layouts (from LeRobot's own code):
- v3.0: `meta/episodes/chunk-*/file-*.parquet` (one row per episode, rows in episode order), episodes
  concatenated in `videos/<key>/chunk-C/file-F.mp4` from `videos/<key>/from_timestamp`.
- v2.x: `meta/episodes.jsonl` ({episode_index, tasks, length}), `meta/tasks.jsonl`, one
  `data/chunk-C/episode_NNNNNN.parquet` and `videos/chunk-C/<key>/episode_NNNNNN.mp4` per episode.

As real datasets write them (`metadata` reads and checks the metadata; a defect is one error line or one
rejected episode): the default camera is the first declared one whose files exist (GR00T's samples declare
a camera they do not ship); fps may be a float; `frame_index` may be absent (file order is frame order);
task lists may hold annotations beside the instruction ("valid"); `splits` may name more episodes than exist.
`action` and `observation.state` columns, where present, are read at the stored positions (`vectors`).
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from vlcdata.core import lfs, limits, safejson
from vlcdata.core.episode import make_key
from vlcdata.core.errors import DataError, UserError
from vlcdata.formats.lerobot import guard
from vlcdata.formats.lerobot import layout as fmt
from vlcdata.formats.lerobot import metadata as meta_io
from vlcdata.formats.lerobot.cameras import choose_camera, declared_cameras, instruction_of
from vlcdata.formats.lerobot.frames_meta import FrameFacts
from vlcdata.formats.lerobot.video import VideoCache

NUMERIC_DTYPES = ("float32", "float64", "float16", "int64", "int32", "int16", "int8", "uint8", "bool")

SUCCESS_EPISODE_FIELDS = ("success", "is_success", "episode_success")
EPISODES_TABLE = "meta/episodes/*.parquet"
UPFRONT_V2_EPISODES = 5000  # v2.x: one data file per episode; above this the up-front label check is skipped
class LeRobotEpisodes:
    """Episodes of one LeRobot dataset; `meta(i)` is like a WebDataset sample's KEY.json."""

    def __init__(self, root: Path, camera: str | None = None, name: str | None = None, check: bool = True) -> None:
        self.root = Path(root)
        if (self.root / "meta_data/info.json").is_file() and not (self.root / fmt.INFO).is_file():
            raise UserError(f"{self.root} is a LeRobot v1.x dataset (meta_data/), not supported: convert it with "
                            f"LeRobot's convert_dataset_v1_to_v2.py (then v2.0 -> v2.1) and ingest the result")
        if not (self.root / fmt.INFO).is_file():
            raise UserError(f"{self.root} is not a LeRobot dataset (no {fmt.INFO}){_one_level_down(self.root)}")
        self.info = meta_io.read_info(self.root)
        self.version = str(self.info.get("codebase_version", "v?"))
        major = fmt.version_tuple(self.version)[:1]
        if major not in ((2,), (3,)):
            raise UserError(f"{self.root}: LeRobot codebase {self.version} is not supported (v2.x or v3.0); "
                            "convert it with LeRobot's conversion scripts, or set codebase_version in meta/info.json "
                            "if the layout is v2.x or v3.0")
        self.v3 = major == (3,)
        self.fps = float(self.info["fps"])
        self.name = name or self.root.name
        where = str(self.root / fmt.INFO)
        self._data_path = meta_io.PathTemplate.parse(self.info, "data_path", major[0], where)
        self._video_path = meta_io.PathTemplate.parse(self.info, "video_path", major[0], where)
        self._chunks = int(self.info.get("chunks_size", fmt.CHUNKS_SIZE))
        features = self.info["features"]
        self._episodes = meta_io.load_episodes_v3(self.root) if self.v3 else meta_io.load_episodes_v2(self.root)
        self._splits = fmt.parse_splits(self.info.get("splits") or {}, len(self._episodes), where)
        self.ours = bool(self._episodes) and "vlc/key" in self._episodes[0]
        self._table_cache: tuple[Any, Any] = (None, None)
        self._videos = VideoCache()
        self._check_files_present()
        self.camera = choose_camera(self.info, camera, str(self.root), self._camera_has_files)
        self.camera_is_video = features[self.camera]["dtype"] == "video"
        self._check_not_pointers()
        self._facts = FrameFacts(self.root, self.info, len(self._episodes), self.data_file, self.v3)
        self.notes: list[str] = []  # one line each, for the user and the manifest: what was decided and why
        self.disagreements: list[dict[str, Any]] = []
        if check and not self.ours and (self.v3 or len(self) <= UPFRONT_V2_EPISODES):
            self._facts.scan_all()
            self.disagreements = self._caption_disagreements()
            self._success_notes()
        self.vector_columns = {f: c for f, c in fmt.VECTOR_FEATURES.items()
                               if features.get(c, {}).get("dtype") in NUMERIC_DTYPES}

    def _check_files_present(self) -> None:
        """A copy with the metadata but not the data files (`meta/` only): one line naming what is missing."""
        try:
            rel = self.data_file(0).relative_to(self.root) if len(self) else None
        except DataError:
            return
        if rel is not None and not (self.root / rel.parts[0]).exists():
            raise UserError(f"{self.root}: no {rel.parts[0]}/ directory, only the metadata: the episodes' data "
                            f"files (e.g. {rel}) are missing; download data/ and videos/ too (e.g. `hf download "
                            f"REPO --repo-type dataset --local-dir {self.root}`)")

    def _check_not_pointers(self) -> None:
        """The first episode's data and video files as Git LFS pointers: the whole clone lacks its LFS files."""
        if not len(self):
            return
        try:
            paths = [self.data_file(0)] + ([self._video_file(0, self.camera)[0]] if self.camera_is_video else [])
        except DataError:
            return
        for path in paths:
            if lfs.is_pointer(path):
                raise UserError(lfs.pointer_message(path.relative_to(self.root), self.root))

    def _caption_disagreements(self) -> list[dict[str, Any]]:
        """Episodes whose episode tables name another instruction than their frames' task_index (which the
        caption follows), with one note saying how many."""
        sources = [(EPISODES_TABLE if self.v3 else "meta/episodes.jsonl", {i: self.tasks(i) for i in
                                                                            range(len(self))})]
        if self.v3 and (self.root / "meta/episodes.jsonl").is_file():
            try:
                rows = meta_io.load_episodes_v2(self.root)
                sources.append(("meta/episodes.jsonl", {r["episode_index"]: r["tasks"] for r in rows}))
            except UserError:
                pass
        found = []
        for i in range(len(self)):
            chosen = instruction_of(self._facts.tasks.get(i) or self.tasks(i))
            differ = {where: instruction_of(tasks[i]) for where, tasks in sources if i in tasks}
            differ = {w: t for w, t in differ.items() if t and t != chosen}
            if differ and i in self._facts.tasks:
                found.append({"episode": i, "caption": chosen, **differ})
        if found:
            wheres = sorted({w for d in found for w in d if w.startswith("meta/")})
            e = found[0]
            self.notes.append(
                f"{len(found)} of {len(self)} episodes name another task in {' and '.join(wheres)} than their "
                f"frames' task_index (e.g. episode {e['episode']}: {e['caption']!r} by task_index, "
                f"{next(e[w] for w in wheres if w in e)!r} in {next(w for w in wheres if w in e)}); captions "
                "follow task_index, as LeRobot's reader does")
        return found

    def _success_notes(self) -> None:
        """A per-frame success column in the data that info.json does not declare: ignored (see
        `frames_meta`), and said, with how many episodes it would have made failures."""
        col = self._facts.undeclared_column
        if col is None or any(self._episodes[0].get(f) is not None for f in SUCCESS_EPISODE_FIELDS):
            return
        never = sum(1 for v in self._facts.undeclared.values() if not v)
        self.notes.append(f"per-frame {col} is in the data files but not declared in {fmt.INFO}: ignored, so every "
                          f"episode counts as a success ({never} of {len(self)} episodes never reach {col}=True; "
                          "declare it in info.json's features to use it as failure labels)")

    def _camera_has_files(self, camera: str) -> bool:
        """Whether the first, middle or last episode has this camera's file (an image camera: its column)."""
        n = len(self._episodes)
        for i in sorted({0, n // 2, n - 1}) if n else ():
            try:
                if self.info["features"][camera]["dtype"] == "video":
                    if self._video_file(i, camera)[0].is_file():
                        return True
                elif camera in pq.read_schema(self.data_file(i)).names:
                    return True
            except (DataError, KeyError, OSError, pa.ArrowException):
                continue
        return False

    def __len__(self) -> int:
        return len(self._episodes)

    def __getstate__(self) -> dict[str, Any]:  # open video files do not cross process boundaries
        state = self.__dict__.copy()
        state["_videos"] = None
        state["_table_cache"] = (None, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._videos = VideoCache()

    # ---- per-episode facts ----
    def length(self, i: int) -> int:
        """Frames of episode i in the dataset (its stored frames for this project's output)."""
        return int(self._episodes[i]["length"])

    def tasks(self, i: int) -> list[str]:
        return list(self._episodes[i].get("tasks") or [])

    def _success(self, i: int) -> bool:
        row = self._episodes[i]
        for f in SUCCESS_EPISODE_FIELDS:
            if row.get(f) is not None:
                return bool(row[f])
        column = self._facts.declared
        if column is None:
            return True
        success = self._facts.episode_success(i)
        if success is None:  # its file could not be scanned: read it (the reason rejects the episode)
            success = self._facts.success[i] = bool(np.any(np.asarray(self.column(i, column), dtype=bool)))
        return success

    def meta(self, i: int) -> dict[str, Any]:
        """The episode's metadata with the fields of `Episode.metadata()` (caption None for a negative;
        `action` / `state` are read apart, by `vectors`)."""
        row = self._episodes[i]
        h, w = self.info["features"][self.camera]["shape"][:2]
        if self.ours:
            return {
                "key": row["vlc/key"], "source": row["vlc/source"], "dataset": row["vlc/dataset"],
                "split": row["vlc/split"], "caption": row["vlc/caption"], "success": bool(row["success"]),
                "task": row["vlc/task"], "frame_steps": list(row["vlc/frame_steps"]),
                "num_steps": int(row["vlc/num_steps"]), "fps": float(row["vlc/source_fps"]),
                "embodiment": row["vlc/embodiment"], "camera": row["vlc/camera"], "group": row["vlc/group"],
                "extra": safejson.loads(row["vlc/extra"] or "{}", "vlc/extra"), "num_frames": self.length(i),
                "height": int(h), "width": int(w),
            }
        tasks = self.tasks(i)
        task = instruction_of(self._facts.episode_tasks(i)) or instruction_of(tasks)  # frames' task_index first
        success = self._success(i)
        split = self._splits[i]
        n = self.length(i)
        return {
            "key": make_key("lerobot", self.name, split, f"{i:06d}"), "source": "lerobot", "dataset": self.name,
            "split": split, "caption": task if success and task else None, "success": success,
            "task": task, "frame_steps": list(range(n)), "num_steps": n, "fps": self.fps,
            "embodiment": self.info.get("robot_type") or "unknown", "camera": self.camera, "group": None,
            "extra": {"episode_index": self._episodes[i]["episode_index"], "tasks": tasks,
                      "codebase_version": self.version},
            "num_frames": n, "height": int(h), "width": int(w),
        }

    # ---- files ----
    def _video_file(self, i: int, camera: str) -> tuple[Path, float]:
        row = self._episodes[i]
        if self.v3:
            k = f"videos/{camera}"
            if f"{k}/chunk_index" not in row:
                raise DataError(f"episodes metadata has no {k}/chunk_index")  # no video of this camera
            rel = self._video_path.render(video_key=camera, chunk_index=row.get(f"{k}/chunk_index"),
                                          file_index=row.get(f"{k}/file_index"))
            start = row.get(f"{k}/from_timestamp") or 0.0
            if not isinstance(start, int | float):
                raise DataError(f"{k}/from_timestamp {start!r} is not a number")
            return self.root / rel, float(start)
        ep = row["episode_index"]
        rel = self._video_path.render(video_key=camera, episode_chunk=ep // self._chunks, episode_index=ep)
        return self.root / rel, 0.0

    def data_file(self, i: int) -> Path:
        row = self._episodes[i]
        if self.v3:
            rel = self._data_path.render(chunk_index=row.get("data/chunk_index"), file_index=row.get("data/file_index"))
        else:
            ep = row["episode_index"]
            rel = self._data_path.render(episode_chunk=ep // self._chunks, episode_index=ep)
        return self.root / rel

    def _episode_table(self, i: int, columns: list[str]) -> pa.Table:
        """Episode i's rows of these data columns in frame order (by frame_index where the file has one,
        else file order); DataError when the file is missing or holds a different number of frames."""
        path = self.data_file(i)
        if not path.is_file():
            raise DataError(f"{path}: data file missing")
        guard.check_file(self.root, path)
        guard.parquet_rows(path, None if self.v3 else self.length(i), "frames")  # footer only, before reading
        try:
            names = pq.read_schema(path).names
            absent = [c for c in columns if c not in names]
            if absent:
                raise DataError(f"{path.name}: no column {', '.join(absent)}")
            order = [c for c in ("frame_index", "index") if c in names][:1]
            wanted = [*dict.fromkeys([*columns, *(["episode_index"] if self.v3 else []), *order])]
            episode = self._episodes[i]["episode_index"]
            if self.v3 and self.camera in columns:  # image bytes: only this episode's rows
                table = pq.read_table(path, columns=wanted, filters=[("episode_index", "==", episode)])
            elif self.v3:  # small columns: read the file's columns once for all its episodes
                cached_key, table = self._table_cache
                if cached_key != (path, tuple(columns)):
                    table = pq.read_table(path, columns=wanted)
                    self._table_cache = ((path, tuple(columns)), table)
                table = table.filter(pc.equal(table.column("episode_index"), episode))
            else:
                table = pq.read_table(path, columns=[*dict.fromkeys([*columns, *order])])
        except (pa.ArrowException, OSError) as exc:
            raise DataError(lfs.pointer_hint(path) or f"{path.name}: unreadable parquet ({type(exc).__name__})") \
                from None
        if order:
            table = table.take(pa.array(np.argsort(np.asarray(table.column(order[0])), kind="stable")))
        if table.num_rows != self.length(i):
            raise DataError(f"{path.name}: {table.num_rows} rows for episode {i}, its metadata says "
                            f"{self.length(i)} frames")
        return table

    def column(self, i: int, column: str) -> list[Any]:
        """Episode i's per-frame values of one data column, in frame order."""
        return self._episode_table(i, [column]).column(column).to_pylist()

    def vectors(self, i: int, positions: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """float32 [n, D] `action` / `state` rows of episode i at these frame positions, where the dataset
        has them (our own output: its rows without the padding of mixed-size sources)."""
        cols = list(self.vector_columns.values())
        if not cols:
            return {}
        table = self._episode_table(i, cols)
        pos = np.asarray(positions, dtype=np.int64)
        row = self._episodes[i]
        out = {}
        for field, col in self.vector_columns.items():
            values = np.asarray(table.column(col).to_pylist(), dtype=np.float32)
            values = values.reshape(len(values), -1)[pos]
            dim = row.get(f"vlc/{field}_dim")
            if self.ours and dim is not None:
                if dim == 0:
                    continue
                values = values[:, :dim]
            out[field] = values
        return out

    def frames(self, i: int, positions: Sequence[int] | np.ndarray | None = None, camera: str | None = None,
               transform: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """uint8 [n, H, W, 3] frames of episode i at these frame positions (all if None) of `camera` (the
        chosen one by default); decodes only those, each passed through `transform` (a resize) as it is
        decoded, so a large source never holds more than one full-size frame."""
        camera = camera or self.camera
        n = self.length(i)
        pos = np.arange(n) if positions is None else np.asarray(positions, dtype=np.int64).reshape(-1)
        if len(pos) and (pos.min() < 0 or pos.max() >= n):
            raise IndexError(f"episode {i} has {n} frames; asked for positions {pos.min()}..{pos.max()}")
        keep = transform if transform is not None else (lambda frame: frame)
        if self.info["features"][camera]["dtype"] != "video":
            images = self.column(i, camera)
            return np.stack([keep(_decode_image(images[int(p)])) for p in pos])
        path, start = self._video_file(i, camera)
        video = self._videos.get(guard.check_file(self.root, path))
        ctx = video.stream.codec_context
        guard.check_video_size(path.name, int(ctx.width), int(ctx.height),
                               self.info["features"][camera].get("shape"))
        return video.frames_at([start + int(p) / self.fps for p in pos], transform)

    def cameras_with_content(self, i: int, positions: Sequence[int] | np.ndarray) -> list[str]:
        """The other declared cameras whose frames at these positions of episode i are not all black."""
        found = []
        for cam in declared_cameras(self.info):
            if cam == self.camera:
                continue
            try:
                if self.frames(i, positions, camera=cam).max() > 0:
                    found.append(cam)
            except (DataError, KeyError, OSError, ValueError):
                continue
        return found

    def episode_files(self, i: int) -> list[Path]:
        """The files episode i is read from (data, and the chosen camera's video): what a rerun watches to
        retry an episode rejected for a file that was missing or broken."""
        out = []
        for get in (lambda: self.data_file(i), lambda: self._video_file(i, self.camera)[0]):
            try:
                out.append(get())
            except (DataError, KeyError, TypeError, IndexError):
                continue
        return out if self.camera_is_video else out[:1]

    def close(self) -> None:
        self._videos.clear()


def _one_level_down(root: Path) -> str:
    """'; ...: --root X' for the datasets one directory below `root` (a --root one level too high)."""
    try:
        found = sorted(p.parent.parent for p in root.glob(f"*/{fmt.INFO}"))
    except OSError:
        return ""
    if not found:
        return ""
    shown = ", ".join(f"--root {p}" for p in found[:3]) + (f" ({len(found)} in all)" if len(found) > 3 else "")
    return f"; one level down {'is a dataset' if len(found) == 1 else 'are datasets'}: {shown}"


def _decode_image(value: Any) -> np.ndarray:
    data = value.get("bytes") if isinstance(value, dict) else value
    if not data:
        raise DataError("image feature without embedded bytes")
    try:
        with Image.open(io.BytesIO(data)) as im:
            limits.check_image(*im.size, "embedded image")  # from the header, before decoding
            return np.asarray(im.convert("RGB"))
    except DataError:
        raise
    except Exception as exc:  # PIL raises many types on bad data
        raise DataError(f"undecodable image ({type(exc).__name__})") from None
