"""Small LeRobot datasets laid out as converters publish them, for the wild-data and conformance tests.

`build_v3` writes what LeRobot's `convert_dataset_v21_to_v30.py` (and `LeRobotDataset` v3.0) write: several
episodes per data parquet and per MP4 (`from_timestamp` into the concatenated video), meta/tasks.parquet with
the task string as the pandas index, meta/episodes/chunk-000/file-000.parquet with `tasks`, `length`,
`data/*`, `videos/<key>/*` and `stats/*` columns. `build_v2` writes v2.0/v2.1 (per-episode parquet and
MP4, meta/episodes.jsonl, meta/tasks.jsonl; v2.1 adds meta/episodes_stats.jsonl). Frames are uniform
colours that encode (episode, frame, camera), so a test can tell which frames were read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vlcdata.formats.lerobot.video import VideoEncoder

H, W = 32, 48


def colour(e: int, t: int, cam: int = 0) -> tuple[int, int, int]:
    return 30 + 50 * (e % 4) + 10 * cam, 20 + 4 * (t % 40), 200 - 4 * (t % 40)


def frames_of(e: int, n: int, cam: int = 0, black: bool = False) -> np.ndarray:
    f = np.zeros((n, H, W, 3), np.uint8)
    if not black:
        for t in range(n):
            f[t] = colour(e, t, cam)
    return f


def png(frame: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def _video_feature(fps: float, codec: str) -> dict[str, Any]:
    return {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
            "info": {"video.fps": fps, "video.codec": codec, "video.pix_fmt": "yuv420p"}}


def _base_features(extra: dict[str, Any]) -> dict[str, Any]:
    return {"action": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None}, **extra}


def tasks_parquet(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by the task string."""
    import pandas as pd

    pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks)).to_parquet(path)


def build_v3(root: Path, episodes: list[dict[str, Any]], *, cameras: tuple[str, ...] = ("observation.images.top",),
             fps: int = 10, codec: str = "libx264", gop: int = 10, per_file: int = 100,
             episodes_jsonl: bool = False, extra_features: dict[str, Any] | None = None,
             extra_columns: dict[str, Any] | None = None, info_changes: dict[str, Any] | None = None) -> Path:
    """episodes: {"length", "task" (what every frame's task_index names), optional "meta_task" (what the
    episode tables say instead), "black" (camera indices all black), "columns" ({name: per-frame list})}."""
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    tasks = list(dict.fromkeys([e["task"] for e in episodes] + [e.get("meta_task", e["task"]) for e in episodes]))
    features = {**{c: _video_feature(fps, "h264" if codec == "libx264" else "av1") for c in cameras},
                **_base_features(extra_features or {})}
    info = {"codebase_version": "v3.0", "robot_type": "toyarm", "total_episodes": len(episodes),
            "total_frames": sum(e["length"] for e in episodes), "total_tasks": len(tasks), "chunks_size": 1000,
            "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features, **(info_changes or {})}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    tasks_parquet(root / "meta/tasks.parquet", tasks)
    rows, cols, index = [], {k: [] for k in ("action", "timestamp", "frame_index", "episode_index", "index",
                                              "task_index", *(extra_columns or {}))}, 0
    encoders: dict[tuple[str, int], VideoEncoder] = {}
    for e, ep in enumerate(episodes):
        n, file = ep["length"], e // per_file
        row = {"episode_index": e, "tasks": [ep.get("meta_task", ep["task"])], "length": n,
               "data/chunk_index": 0, "data/file_index": file, "dataset_from_index": index,
               "dataset_to_index": index + n, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
               "stats/action/mean": [0.0, 0.0]}
        for c, cam in enumerate(cameras):
            enc = encoders.get((cam, file))
            if enc is None:
                enc = encoders[(cam, file)] = VideoEncoder(
                    root / f"videos/{cam}/chunk-000/file-{file:03d}.mp4", fps, codec=codec, gop=gop)
            first = enc.add(frames_of(e, n, c, black=c in ep.get("black", ())))
            row.update({f"videos/{cam}/chunk_index": 0, f"videos/{cam}/file_index": file,
                        f"videos/{cam}/from_timestamp": first / fps, f"videos/{cam}/to_timestamp": (first + n) / fps})
        rows.append(row)
        cols["action"] += [[float(e), t / 10] for t in range(n)]
        cols["timestamp"] += [t / fps for t in range(n)]
        cols["frame_index"] += list(range(n))
        cols["episode_index"] += [e] * n
        cols["index"] += list(range(index, index + n))
        cols["task_index"] += [tasks.index(ep["task"])] * n
        for k, v in (extra_columns or {}).items():
            cols[k] += v(e, n) if callable(v) else [v] * n
        index += n
    for enc in encoders.values():
        enc.close()
    files = sorted({e // per_file for e in range(len(episodes))})
    for file in files:
        lo, hi = rows[file * per_file]["dataset_from_index"], rows[min((file + 1) * per_file, len(rows)) - 1][
            "dataset_to_index"]
        table = pa.table({k: v[lo:hi] for k, v in cols.items()})
        table = table.set_column(0, "action", pa.array(cols["action"][lo:hi], pa.list_(pa.float32(), 2)))
        table = table.set_column(1, "timestamp", pa.array(cols["timestamp"][lo:hi], pa.float32()))
        path = root / f"data/chunk-000/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    if episodes_jsonl:  # left over from the v2.1 copy this was converted from
        (root / "meta/episodes.jsonl").write_text("".join(
            json.dumps({"episode_index": e, "tasks": [ep["task"]], "length": ep["length"]}) + "\n"
            for e, ep in enumerate(episodes)))
    return root


def build_v2(root: Path, episodes: list[dict[str, Any]], *, version: str = "v2.1",
             camera: str = "observation.images.top", fps: int = 10, codec: str = "libx264", gop: int = 10,
             data_path: str = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
             video_path: str = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
             extra_features: dict[str, Any] | None = None, extra_columns: dict[str, Any] | None = None,
             camera_dtype: str = "video", episode_tasks: bool = True) -> Path:
    """A v2.0 / v2.1 dataset (episodes: {"length", "task"}). camera_dtype "image": PNG bytes in the parquet
    (as LeRobot stores image features) instead of MP4s; episode_tasks False: episodes.jsonl lists no tasks
    (the frames' task_index alone names them)."""
    (root / "meta").mkdir(parents=True)
    tasks = list(dict.fromkeys(e["task"] for e in episodes))
    info = {"codebase_version": version, "robot_type": "toyarm", "total_episodes": len(episodes),
            "total_frames": sum(e["length"] for e in episodes), "total_tasks": len(tasks),
            "total_videos": len(episodes), "total_chunks": 1, "chunks_size": 1000, "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": data_path, "video_path": video_path,
            "features": {camera: _video_feature(fps, "h264") if camera_dtype == "video" else
                         {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]},
                         **_base_features(extra_features or {})}}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                   for i, t in enumerate(tasks)))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e, "tasks": [ep["task"]] if episode_tasks else [], "length": ep["length"]})
        + "\n" for e, ep in enumerate(episodes)))
    if version == "v2.1":
        (root / "meta/episodes_stats.jsonl").write_text("".join(
            json.dumps({"episode_index": e, "stats": {}}) + "\n" for e in range(len(episodes))))
    index = 0
    for e, ep in enumerate(episodes):
        n = ep["length"]
        rel = data_path.format(episode_chunk=0, chunk_index=0, episode_index=e)
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        table = {"action": pa.array([[float(e), t / 10] for t in range(n)], pa.list_(pa.float32(), 2)),
                 "timestamp": pa.array([t / fps for t in range(n)], pa.float32()),
                 "frame_index": pa.array(range(n), pa.int64()), "episode_index": pa.array([e] * n, pa.int64()),
                 "index": pa.array(range(index, index + n), pa.int64()),
                 "task_index": pa.array([tasks.index(ep["task"])] * n, pa.int64())}
        for k, v in (extra_columns or {}).items():
            table[k] = pa.array(v(e, n) if callable(v) else [v] * n)
        if camera_dtype == "image":
            table[camera] = pa.array([{"bytes": png(f), "path": None} for f in frames_of(e, n)],
                                     pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        pq.write_table(pa.table(table), root / rel)
        index += n
        if camera_dtype == "image":
            continue
        enc = VideoEncoder(root / video_path.format(episode_chunk=0, chunk_index=0, video_key=camera, episode_index=e),
                           fps, codec=codec, gop=gop)
        enc.add(frames_of(e, n))
        enc.close()
    return root
