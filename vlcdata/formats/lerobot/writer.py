"""LeRobot v3.0 sink: every work unit encodes one MP4, `finalize` writes the LeRobot metadata.

Layout written (codebase v3.0, readable by LeRobot's `LeRobotDataset`):

    videos/<video_key>/chunk-CCC/file-FFF.mp4   one per work unit (file number = unit index), its episodes
                                                concatenated; written by the unit, atomically
    .vlcdata/lerobot/unit-NNNNNN.json           the unit's episode records (metadata, place in the MP4,
                                                pixel stats, the unit's pixel histogram); written by the unit
    data/chunk-CCC/file-FFF.parquet             per-frame rows in global order       } written by
    meta/episodes/chunk-CCC/file-FFF.parquet    one row per episode, episodes 0..N-1  } `finalize`
    meta/tasks.parquet, meta/stats.json         tasks (string = pandas index), stats  } from the unit
    meta/info.json                              written last                          } records

Global episode order is (split, unit, order within unit), so every split is one contiguous range in
info.json's `splits`. `finalize` is a pure function of the unit records: rerunning it (after a crash or
a resumed run) rewrites the same files and removes stale ones.

Frames: the stored frames (K per episode, see `vlcdata.core.sampling.storage_indices`) are consecutive video
frames at a nominal `fps` (default 10, one rate for the whole dataset as LeRobot requires; 10 Hz is a
typical robot control rate, so a LeRobot viewer plays 48 stored frames in ~5 s). The true original step
of each frame is the per-frame `frame_step` column; the source's real rate is `vlc/source_fps`.

Actions and states: where episodes carry them (`Episode.action` / `.state`), the per-frame `action` and
`observation.state` features hold one row per *stored* frame: the action taken at that frame's original
step (`frame_step`) and the state observed there, not an action that moves from one stored frame to the
next (stored frames are K of the episode's steps). One width per dataset, as LeRobot requires: narrower
rows (datasets mixing robots) are zero-padded, and the per-episode `vlc/action_dim` / `vlc/state_dim`
give each episode's own width (0: the episode has none).

Task per episode: the caption; a failure (no caption) gets its task name instead, and the per-episode
and per-frame `negative` flag (caption-less: use only as a negative) and `success` flag tell them apart.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vlcdata.core import safejson
from vlcdata.core.episode import VECTOR_FIELDS, Episode
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import atomic_path, atomic_write_json, checked_path, sha256_file
from vlcdata.formats.lerobot import layout as fmt
from vlcdata.formats.lerobot.parquet_meta import hf_metadata, tasks_table
from vlcdata.formats.lerobot.stats import array_stats, frame_histogram, histogram_stats
from vlcdata.formats.lerobot.video import CODEC, GOP, PIX_FMT, VideoEncoder

SPLIT_ORDER = ("train", "val", "validation", "test")
ROWS_PER_DATA_FILE = 1_000_000  # ~20k episodes of 48 frames; an episode never spans two files
EPISODES_PER_META_FILE = 20_000
CODEC_NAMES = {"libx264": "h264", "libx265": "hevc", "libsvtav1": "av1"}


class Stored(NamedTuple):
    """One episode to write: its unit's staging record, and the episode's entry in it."""

    unit: dict[str, Any]
    episode: dict[str, Any]


class FileRows(NamedTuple):
    """The global frame rows [start, stop) of one data file."""

    start: int
    stop: int


class EpisodeRows(NamedTuple):
    """The global frame rows [start, stop) of one episode, and the data file that holds them."""

    start: int
    stop: int
    data_file: int


def staging_rel_path(unit_index: int) -> str:
    return f"{fmt.STAGING_DIR}/unit-{unit_index:06d}.json"


class LeRobotUnit:
    """One work unit: its episodes go into one MP4 and one staging record."""

    def __init__(self, out_dir: Path, unit_index: int, sink: LeRobotSink) -> None:
        self.out_dir, self.unit_index, self.sink = Path(out_dir), unit_index, sink
        self.video_rel = fmt.video_rel_path(sink.video_key, unit_index)
        self.encoder = VideoEncoder(checked_path(self.out_dir, self.video_rel), sink.fps, codec=sink.codec,
                                    gop=sink.gop, crf=sink.crf)
        self.episodes: list[dict[str, Any]] = []
        self.hist = np.zeros((3, 256), np.int64)  # the unit's pixel histogram: exact dataset-wide stats

    def write(self, episode: Episode) -> None:
        size = episode.frames.shape[1:3]
        if self.encoder.frames and size != (self.encoder.height, self.encoder.width):  # refused before writing
            raise DataError(f"{episode.key}: frames are {size[1]}x{size[0]}, this unit's video is "
                            f"{self.encoder.width}x{self.encoder.height} (a LeRobot dataset has one frame size)")
        first = self.encoder.add(episode.frames)
        hist = frame_histogram(episode.frames)
        self.episodes.append({
            "meta": episode.metadata(),
            "from_frame": first,
            "length": episode.num_frames,
            "image_stats": histogram_stats(hist, episode.num_frames),
        })
        self.hist += hist

    def commit(self) -> list[dict[str, Any]]:
        if not self.episodes:
            self.encoder.abort()
            return []
        video = self.encoder.close()
        staging = checked_path(self.out_dir, staging_rel_path(self.unit_index))
        atomic_write_json(staging, {
            "unit": self.unit_index,
            "video_key": self.sink.video_key,
            "video_file": self.video_rel,
            "fps": self.sink.fps,
            "codec": self.encoder.codec,  # the fallback for tiny frames may differ from the sink's
            "height": self.encoder.height,
            "width": self.encoder.width,
            "frames": self.encoder.frames,
            "hist": self.hist.tolist(),
            "episodes": self.episodes,
        })
        splits = ",".join(sorted({e["meta"]["split"] for e in self.episodes}))
        return [
            {"file": self.video_rel, "split": splits, "sha256": sha256_file(video), "bytes": video.stat().st_size,
             "episodes": len(self.episodes), "role": "video"},
            {"file": staging_rel_path(self.unit_index), "split": splits, "sha256": sha256_file(staging),
             "bytes": staging.stat().st_size, "episodes": 0, "role": "staging"},
        ]

    def abort(self) -> None:
        self.encoder.abort()


def _split_rank(split: str) -> tuple[int, str]:
    return (SPLIT_ORDER.index(split) if split in SPLIT_ORDER else len(SPLIT_ORDER), split)


def load_unit_records(out_dir: Path, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The staging records of all units, in unit order."""
    units = []
    for rec in sorted(records, key=lambda r: r["index"]):
        for f in rec["files"]:
            if f.get("role") == "staging":
                units.append(safejson.load_file(checked_path(Path(out_dir), f["file"])))
    return units


def _write_parquet(path: Path, table: pa.Table) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="snappy")


def _cleanup_stale(out_dir: Path, pattern_dir: str, keep: set[str]) -> None:
    base = out_dir / pattern_dir
    if not base.is_dir():
        return
    for p in base.glob("*/*.parquet"):
        rel = p.relative_to(out_dir).as_posix()
        if rel not in keep and checked_path(out_dir, rel):  # never through a symlink leading out of OUT
            p.unlink()


class LeRobotSink:
    """Writes a LeRobot v3.0 dataset (see the module docstring for the layout)."""

    name = "lerobot"

    def __init__(self, fps: int = 10, video_key: str = fmt.DEFAULT_VIDEO_KEY, codec: str = CODEC, gop: int = GOP,
                 crf: int | None = None, robot_type: str | None = None) -> None:
        if int(fps) != fps or fps < 1:
            raise ValueError(f"fps must be a positive integer (LeRobot stores one int rate), got {fps}")
        if "/" in video_key or not video_key:
            raise ValueError(f"video_key {video_key!r} must be a non-empty name without '/'")
        self.fps, self.video_key, self.codec, self.gop, self.crf = int(fps), video_key, codec, gop, crf
        self.robot_type = robot_type

    def open_unit(self, out_dir: Path, unit_index: int) -> LeRobotUnit:
        return LeRobotUnit(out_dir, unit_index, self)

    # ---- finalize: merge unit records into the LeRobot metadata ----
    def finalize(self, out_dir: Path, records: list[dict[str, Any]]) -> None:
        out_dir = Path(out_dir)
        units = load_unit_records(out_dir, records)
        eps = [Stored(u, e) for u in units for e in u["episodes"]]
        eps.sort(key=lambda ue: _split_rank(ue.episode["meta"]["split"]))  # stable: unit order kept within a split
        if not eps:
            raise UserError("no episodes to write (all were rejected or none were found): "
                            "a LeRobot dataset needs at least one")
        sizes = {(u["height"], u["width"]) for u, _ in eps}
        if len(sizes) > 1:
            raise ValueError(f"episodes have different frame sizes {sorted(sizes)}: a LeRobot dataset needs one")
        codecs = {u["codec"] for u, _ in eps}
        if len(codecs) > 1:
            raise ValueError(f"units used different codecs {sorted(codecs)}")
        keys = {u["video_key"] for u, _ in eps}
        if len(keys) > 1:
            raise ValueError(f"units used different video keys {sorted(keys)}")
        height, width = sizes.pop()
        fps = units[0]["fps"]
        video_key = keys.pop()

        tasks: list[str] = []
        task_index: dict[str, int] = {}
        for _, e in eps:
            t = episode_task(e["meta"])
            if t not in task_index:
                task_index[t] = len(tasks)
                tasks.append(t)

        dims = vector_dims(e for _, e in eps)
        features = self._features(video_key, height, width, fps, units[0]["codec"], dims)
        data_files, ep_rows, frame_cols = self._data(eps, task_index, fps, dims)
        keep_data = set()
        for file_no, (start, stop) in enumerate(data_files):
            chunk, file = fmt.chunk_file(file_no)
            rel = fmt.DATA_PATH.format(chunk_index=chunk, file_index=file)
            table = pa.table({k: _column(v[start:stop]) for k, v in frame_cols.items()})
            table = table.cast(pa.schema([(k, _arrow_type(features[k])) for k in frame_cols]))
            table = table.replace_schema_metadata({b"huggingface": hf_metadata(features, list(frame_cols))})
            _write_parquet(checked_path(out_dir, rel), table)
            keep_data.add(rel)
        _cleanup_stale(out_dir, "data", keep_data)

        ep_stats = [self._episode_stats(u, e, row, frame_cols, video_key) for (u, e), row in zip(eps, ep_rows,
                                                                                               strict=True)]
        keep_meta = set()
        for file_no, start in enumerate(range(0, len(eps), EPISODES_PER_META_FILE)):
            chunk, file = fmt.chunk_file(file_no)
            rel = fmt.EPISODES_PATH.format(chunk_index=chunk, file_index=file)
            stop = min(start + EPISODES_PER_META_FILE, len(eps))
            rows = [self._episode_row(eps[i], i, ep_rows[i], ep_stats[i], video_key, fps, (chunk, file), dims)
                    for i in range(start, stop)]
            _write_parquet(checked_path(out_dir, rel), pa.Table.from_pylist(rows))
            keep_meta.add(rel)
        _cleanup_stale(out_dir, fmt.EPISODES_DIR, keep_meta)

        _write_parquet(checked_path(out_dir, fmt.TASKS), tasks_table(tasks))
        atomic_write_json(checked_path(out_dir, fmt.STATS), self._dataset_stats(units, eps, frame_cols, video_key))
        atomic_write_json(checked_path(out_dir, fmt.INFO), self._info(eps, tasks, features, fps))

    def _features(self, video_key: str, height: int, width: int, fps: int, codec: str,
                  dims: dict[str, int]) -> dict[str, Any]:
        video = {
            "dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": height, "video.width": width, "video.codec": CODEC_NAMES.get(codec, codec),
                     "video.pix_fmt": PIX_FMT, "video.is_depth_map": False, "video.fps": fps,
                     "video.channels": 3, "has_audio": False},
        }
        vectors = {fmt.VECTOR_FEATURES[f]: {"dtype": "float32", "shape": [d], "names": None}
                   for f, d in dims.items()}
        return {video_key: video, **vectors, **fmt.VLC_FRAME_FEATURES, **fmt.REQUIRED_FEATURES}

    def _data(self, eps: list[Stored], task_index: dict[str, int], fps: int,
              dims: dict[str, int]) -> tuple[list[FileRows], list[EpisodeRows], dict[str, np.ndarray]]:
        """Per-frame columns in global order, each episode's row range, and the data-file row ranges.
        `action` / `observation.state`: one row per stored frame, zero-padded to the dataset's widest."""
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("timestamp", "frame_index", "episode_index", "index",
                                                             "task_index", "frame_step", "success", "negative")}
        for f in dims:
            cols[fmt.VECTOR_FEATURES[f]] = []
        ep_rows: list[EpisodeRows] = []
        files: list[FileRows] = []
        row, file_start = 0, 0
        for g, (_, e) in enumerate(eps):
            n = e["length"]
            if row - file_start + n > ROWS_PER_DATA_FILE and row > file_start:
                files.append(FileRows(file_start, row))
                file_start = row
            meta = e["meta"]
            fi = np.arange(n, dtype=np.int64)
            cols["timestamp"].append((fi / fps).astype(np.float32))
            cols["frame_index"].append(fi)
            cols["episode_index"].append(np.full(n, g, np.int64))
            cols["index"].append(np.arange(row, row + n, dtype=np.int64))
            cols["task_index"].append(np.full(n, task_index[episode_task(meta)], np.int64))
            cols["frame_step"].append(np.asarray(meta["frame_steps"], np.int64))
            cols["success"].append(np.full(n, bool(meta["success"])))
            cols["negative"].append(np.full(n, meta["caption"] is None))
            for f, d in dims.items():
                rows = np.zeros((n, d), np.float32)
                if meta.get(f) is not None:
                    values = np.asarray(meta[f], np.float32).reshape(n, -1)
                    rows[:, :values.shape[1]] = values
                cols[fmt.VECTOR_FEATURES[f]].append(rows)
            ep_rows.append(EpisodeRows(row, row + n, len(files)))
            row += n
        files.append(FileRows(file_start, row))
        return files, ep_rows, {k: np.concatenate(v) for k, v in cols.items()}

    @staticmethod
    def _episode_stats(unit, e, row: EpisodeRows, frame_cols, video_key) -> dict[str, dict[str, Any]]:
        stats = {k: array_stats(v[row.start:row.stop]) for k, v in frame_cols.items()}
        stats[video_key] = e["image_stats"]
        return stats

    def _episode_row(self, ue: Stored, g: int, row: EpisodeRows, stats, video_key, fps, meta_file,
                     dims) -> dict[str, Any]:
        unit, e = ue
        meta = e["meta"]
        d_chunk, d_file = fmt.chunk_file(row.data_file)
        v_chunk, v_file = fmt.chunk_file(unit["unit"])
        out: dict[str, Any] = {
            "episode_index": g,
            "tasks": [episode_task(meta)],
            "length": e["length"],
            "data/chunk_index": d_chunk,
            "data/file_index": d_file,
            "dataset_from_index": row.start,
            "dataset_to_index": row.stop,
            f"videos/{video_key}/chunk_index": v_chunk,
            f"videos/{video_key}/file_index": v_file,
            f"videos/{video_key}/from_timestamp": e["from_frame"] / fps,
            f"videos/{video_key}/to_timestamp": (e["from_frame"] + e["length"]) / fps,
        }
        for feat, st in stats.items():
            for k, v in st.items():
                out[f"stats/{feat}/{k}"] = v
        out["meta/episodes/chunk_index"], out["meta/episodes/file_index"] = meta_file
        out.update({
            "success": bool(meta["success"]),
            "negative": meta["caption"] is None,
            "vlc/key": meta["key"],
            "vlc/caption": meta["caption"],
            "vlc/task": meta["task"],
            "vlc/split": meta["split"],
            "vlc/frame_steps": [int(s) for s in meta["frame_steps"]],
            "vlc/num_steps": int(meta["num_steps"]),
            "vlc/source_fps": float(meta["fps"]),
            "vlc/dataset": meta["dataset"],
            "vlc/source": meta["source"],
            "vlc/embodiment": meta["embodiment"],
            "vlc/camera": meta["camera"],
            "vlc/group": meta.get("group"),
            "vlc/extra": json.dumps(meta.get("extra") or {}, sort_keys=True),
        })
        for f in dims:  # the episode's own width (0: none); rows beyond it are padding
            out[f"vlc/{f}_dim"] = len(meta[f][0]) if meta.get(f) else 0
        return out

    @staticmethod
    def _dataset_stats(units, eps, frame_cols, video_key) -> dict[str, Any]:
        stats = {k: array_stats(v) for k, v in frame_cols.items()}
        hist = np.sum([np.asarray(u["hist"]) for u in units], axis=0)
        stats[video_key] = histogram_stats(hist, sum(e["length"] for _, e in eps))
        return stats

    def _info(self, eps, tasks, features, fps) -> dict[str, Any]:
        splits: dict[str, list[int]] = {}
        for g, (_, e) in enumerate(eps):
            s = e["meta"]["split"]
            splits.setdefault(s, [g, g])[1] = g + 1
        robot = self.robot_type or ",".join(sorted({e["meta"]["embodiment"] for _, e in eps}))
        return {
            "codebase_version": fmt.CODEBASE_VERSION,
            "robot_type": robot,
            "total_episodes": len(eps),
            "total_frames": sum(e["length"] for _, e in eps),
            "total_tasks": len(tasks),
            "chunks_size": fmt.CHUNKS_SIZE,
            "data_files_size_in_mb": fmt.DATA_FILE_SIZE_MB,
            "video_files_size_in_mb": fmt.VIDEO_FILE_SIZE_MB,
            "fps": fps,
            "splits": {s: f"{a}:{b}" for s, (a, b) in splits.items()},
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH,
            "features": features,
        }


def episode_task(meta: dict[str, Any]) -> str:
    """The LeRobot task string of an episode: its caption, or its task name for a caption-less failure."""
    return meta["caption"] if meta["caption"] is not None else meta["task"]


def vector_dims(episodes: Any) -> dict[str, int]:
    """The widest `action` / `state` row of the episodes' records (fields no episode has are left out)."""
    dims: dict[str, int] = {}
    for e in episodes:
        for f in VECTOR_FIELDS:
            if e["meta"].get(f):
                dims[f] = max(dims.get(f, 0), len(e["meta"][f][0]))
    return {f: dims[f] for f in VECTOR_FIELDS if f in dims}


def _column(values: np.ndarray) -> pa.Array:
    """A per-frame column: scalars as they are, [n, D] rows as fixed-size lists (LeRobot's vector layout)."""
    if values.ndim == 2 and values.shape[1] > 1:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
    return pa.array(values.reshape(-1))


def _arrow_type(feature: dict[str, Any]) -> pa.DataType:
    scalar = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[feature["dtype"]]
    width = int(np.prod(feature["shape"]))
    return pa.list_(scalar, width) if width > 1 else scalar
