"""Random access to the episodes of a LeRobot dataset (v3.0, and v2.0/v2.1), decoding only the frames asked for.

`LeRobotEpisodes(root)` reads this project's LeRobot output (its `vlc/*` per-episode columns restore
every Episode field) and real LeRobot datasets (the task string becomes the caption; episodes are failures
only where the dataset says so: a per-episode `success`/`is_success` field, or per-frame
`next.success`/`success`/`is_success` never true in the episode).

Layouts (from LeRobot's own code):
- v3.0: `meta/episodes/chunk-*/file-*.parquet` (one row per episode, rows in episode order), episodes
  concatenated in `videos/<key>/chunk-C/file-F.mp4` from `videos/<key>/from_timestamp`.
- v2.x: `meta/episodes.jsonl` ({episode_index, tasks, length}), `meta/tasks.jsonl`, one
  `data/chunk-C/episode_NNNNNN.parquet` and `videos/chunk-C/<key>/episode_NNNNNN.mp4` per episode.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from PIL import Image

from vlcdata.core.episode import make_key
from vlcdata.core.errors import DataError, UserError
from vlcdata.formats.lerobot import layout as fmt
from vlcdata.formats.lerobot.video import VideoCache

SUCCESS_EPISODE_FIELDS = ("success", "is_success", "episode_success")
SUCCESS_FRAME_FIELDS = ("next.success", "success", "is_success")
V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def choose_camera(info: dict[str, Any], camera: str | None, where: str) -> str:
    """The camera feature to read: `camera` if the dataset has it, else its first video (or image) feature."""
    features = info.get("features", {})
    cams = [k for k, ft in features.items() if ft.get("dtype") in ("video", "image")]
    if not cams:
        raise UserError(f"{where}: the dataset has no video or image feature")
    if camera is None:
        return ([k for k in cams if features[k]["dtype"] == "video"] or cams)[0]
    if camera not in cams:
        raise UserError(f"{where}: no camera {camera!r}; choose one of {', '.join(cams)}")
    return camera


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class LeRobotEpisodes:
    """Episodes of one LeRobot dataset; `meta(i)` is like a WebDataset sample's KEY.json."""

    def __init__(self, root: Path, camera: str | None = None, name: str | None = None) -> None:
        self.root = Path(root)
        if not (self.root / fmt.INFO).is_file():
            raise UserError(f"{self.root} is not a LeRobot dataset (no {fmt.INFO})")
        self.info = fmt.read_info(self.root)
        self.version = str(self.info.get("codebase_version", "v?"))
        major = fmt.version_tuple(self.version)[:1]
        if major not in ((2,), (3,)):
            raise UserError(f"{self.root}: LeRobot codebase {self.version} is not supported (v2.x or v3.0)")
        self.v3 = major == (3,)
        self.fps = float(self.info["fps"])
        self.name = name or self.root.name
        features = self.info.get("features", {})
        self.camera = choose_camera(self.info, camera, str(self.root))
        self.camera_is_video = features[self.camera]["dtype"] == "video"
        self._frame_success = next((f for f in SUCCESS_FRAME_FIELDS if f in features), None)
        self._episodes = self._load_v3() if self.v3 else self._load_v2()
        self._splits = fmt.parse_splits(self.info.get("splits", {}), len(self._episodes))
        self.ours = bool(self._episodes) and "vlc/key" in self._episodes[0]
        self._frame_success_cache: dict[int, bool] = {}
        self._column_cache: tuple[Any, Any] = (None, None)
        self._videos = VideoCache()

    # ---- loading ----
    def _load_v3(self) -> list[dict[str, Any]]:
        paths = sorted((self.root / fmt.EPISODES_DIR).glob("*/*.parquet"))
        if not paths:
            raise UserError(f"{self.root}: no {fmt.EPISODES_DIR}/chunk-*/file-*.parquet")
        rows: list[dict[str, Any]] = []
        for p in paths:
            schema = pq.read_schema(p)
            cols = [c for c in schema.names if not c.startswith("stats/")]
            rows.extend(pq.read_table(p, columns=cols).to_pylist())
        for i, r in enumerate(rows):
            if r.get("episode_index", i) != i:
                raise DataError(f"{self.root}: episodes parquet row {i} holds episode {r.get('episode_index')}")
        return rows

    def _load_v2(self) -> list[dict[str, Any]]:
        path = self.root / "meta/episodes.jsonl"
        if not path.is_file():
            raise UserError(f"{self.root}: no meta/episodes.jsonl")
        rows = sorted(_read_jsonl(path), key=lambda r: r["episode_index"])
        tasks_path = self.root / "meta/tasks.jsonl"
        tasks = {t["task_index"]: t["task"] for t in _read_jsonl(tasks_path)} if tasks_path.is_file() else {}
        for r in rows:
            if "tasks" not in r and "task_index" in r:
                r["tasks"] = [tasks[r["task_index"]]]
        return rows

    def __len__(self) -> int:
        return len(self._episodes)

    def __getstate__(self) -> dict[str, Any]:  # open video files do not cross process boundaries
        state = self.__dict__.copy()
        state["_videos"] = None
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
        if self._frame_success is None:
            return True
        if i not in self._frame_success_cache:
            values = self._frame_column(i, self._frame_success)
            self._frame_success_cache[i] = bool(np.any(np.asarray(values, dtype=bool)))
        return self._frame_success_cache[i]

    def meta(self, i: int) -> dict[str, Any]:
        """The episode's metadata with the fields of `Episode.metadata()` (caption None for a negative)."""
        row = self._episodes[i]
        h, w = self.info["features"][self.camera]["shape"][:2]
        if self.ours:
            return {
                "key": row["vlc/key"], "source": row["vlc/source"], "dataset": row["vlc/dataset"],
                "split": row["vlc/split"], "caption": row["vlc/caption"], "success": bool(row["success"]),
                "task": row["vlc/task"], "frame_steps": list(row["vlc/frame_steps"]),
                "num_steps": int(row["vlc/num_steps"]), "fps": float(row["vlc/source_fps"]),
                "embodiment": row["vlc/embodiment"], "camera": row["vlc/camera"], "group": row["vlc/group"],
                "extra": json.loads(row["vlc/extra"] or "{}"), "num_frames": self.length(i),
                "height": int(h), "width": int(w),
            }
        tasks = self.tasks(i)
        task = tasks[0] if tasks else ""
        success = self._success(i)
        split = self._splits[i]
        n = self.length(i)
        return {
            "key": make_key("lerobot", self.name, split, f"{i:06d}"), "source": "lerobot", "dataset": self.name,
            "split": split, "caption": task if success and task.strip() else None, "success": success,
            "task": task, "frame_steps": list(range(n)), "num_steps": n, "fps": self.fps,
            "embodiment": self.info.get("robot_type") or "unknown", "camera": self.camera, "group": None,
            "extra": {"episode_index": i, "tasks": tasks, "codebase_version": self.version},
            "num_frames": n, "height": int(h), "width": int(w),
        }

    # ---- frames ----
    def _video_path(self, i: int) -> tuple[Path, float]:
        row = self._episodes[i]
        template = self.info.get("video_path")
        if self.v3:
            k = f"videos/{self.camera}"
            rel = (template or fmt.VIDEO_PATH).format(video_key=self.camera, chunk_index=row[f"{k}/chunk_index"],
                                                      file_index=row[f"{k}/file_index"])
            return self.root / rel, float(row.get(f"{k}/from_timestamp") or 0.0)
        chunk = i // int(self.info.get("chunks_size", fmt.CHUNKS_SIZE))
        rel = (template or V2_VIDEO_PATH).format(video_key=self.camera, episode_chunk=chunk, episode_index=i)
        return self.root / rel, 0.0

    def _data_path(self, i: int) -> Path:
        row = self._episodes[i]
        template = self.info.get("data_path")
        if self.v3:
            return self.root / (template or fmt.DATA_PATH).format(chunk_index=row["data/chunk_index"],
                                                                   file_index=row["data/file_index"])
        chunk = i // int(self.info.get("chunks_size", fmt.CHUNKS_SIZE))
        return self.root / (template or V2_DATA_PATH).format(episode_chunk=chunk, episode_index=i)

    def _frame_column(self, i: int, column: str) -> list[Any]:
        """Episode i's per-frame values of a data column, in frame order (v3: one read per data file)."""
        path = self._data_path(i)
        if not path.is_file():
            raise DataError(f"{path}: data file missing")
        if self.v3 and column != self.camera:  # small columns: read the file's column once for all its episodes
            if self._column_cache[0] != (path, column):
                table = pq.read_table(path, columns=[column, "episode_index", "frame_index"])
                self._column_cache = ((path, column), table)
            table = self._column_cache[1]
            mask = np.asarray(table.column("episode_index")) == i
            frame_index = np.asarray(table.column("frame_index"))[mask]
            values = table.column(column).filter(mask).to_pylist()
        else:
            filters = [("episode_index", "==", i)] if self.v3 else None
            table = pq.read_table(path, columns=[column, "frame_index"], filters=filters)
            frame_index = np.asarray(table.column("frame_index"))
            values = table.column(column).to_pylist()
        return [values[j] for j in np.argsort(frame_index, kind="stable")]

    def frames(self, i: int, positions: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """uint8 [n, H, W, 3] frames of episode i at these frame positions (all if None); decodes only those."""
        n = self.length(i)
        pos = np.arange(n) if positions is None else np.asarray(positions, dtype=np.int64).reshape(-1)
        if len(pos) and (pos.min() < 0 or pos.max() >= n):
            raise IndexError(f"episode {i} has {n} frames; asked for positions {pos.min()}..{pos.max()}")
        if not self.camera_is_video:
            images = self._frame_column(i, self.camera)
            return np.stack([_decode_image(images[int(p)]) for p in pos])
        path, start = self._video_path(i)
        return self._videos.get(path).frames_at([start + int(p) / self.fps for p in pos])

    def close(self) -> None:
        self._videos.clear()


def _decode_image(value: Any) -> np.ndarray:
    data = value.get("bytes") if isinstance(value, dict) else value
    if not data:
        raise DataError("image feature without embedded bytes")
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


class LeRobotStoredEpisode:
    """One episode with the `StoredEpisode` shape (`.meta`, `.key`, `.num_frames`, `.frames(positions)`)."""

    def __init__(self, episodes: LeRobotEpisodes, i: int) -> None:
        self._episodes, self.index = episodes, i
        self.meta = episodes.meta(i)

    @property
    def key(self) -> str:
        return self.meta["key"]

    @property
    def num_frames(self) -> int:
        return self._episodes.length(self.index)

    def frames(self, positions: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        return self._episodes.frames(self.index, positions)


def iter_stored_lerobot(
    root: Path, limit: int | None = None, camera: str | None = None
) -> Iterator[LeRobotStoredEpisode]:
    """Episodes of a LeRobot dataset; with `limit`, that many spread evenly over the dataset."""
    episodes = LeRobotEpisodes(root, camera=camera)
    n = len(episodes)
    order = range(n) if limit is None or limit >= n else np.unique(np.linspace(0, n - 1, limit).round().astype(int))
    for i in order:
        yield LeRobotStoredEpisode(episodes, int(i))
