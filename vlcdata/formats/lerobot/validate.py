"""Check a LeRobot v3.0 dataset written by this project against its manifest and the format's rules.

Checks what LeRobot's reader relies on (rows of the episodes table are episodes 0..N-1; per-frame rows in
global `index` order; timestamps = frame_index / fps; every split a contiguous range; each episode's
frames at its `from_timestamp` in the MP4) plus this project's promises (manifest files intact, counts,
stored frames per episode, no all-black episode). Every frame of every video is decoded once. Strict like
the WebDataset validator: each episode's `vlc/*` record must match the Episode schema (`core.schema`),
frames must have the manifest's size, and no file may sit in the dataset that it does not account for.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from vlcdata.core import safejson
from vlcdata.core.errors import DataError
from vlcdata.core.schema import metadata_problems
from vlcdata.formats.base import DATASET_FILES, file_problems, unlisted_files
from vlcdata.formats.lerobot import layout as fmt


def _check_files(directory: Path, manifest: dict[str, Any]) -> list[str]:
    """The first problem of each listed file (a wrong size makes the checksum mismatch too: say it once)."""
    return [p for f in manifest["shards"] for p in file_problems(directory, f)[:1]]


def _read_dir(directory: Path, sub: str) -> list[dict[str, Any]] | None:
    paths = sorted((directory / sub).glob("*/*.parquet"))
    if not paths:
        return None
    rows = []
    for p in paths:
        cols = [c for c in pq.read_schema(p).names if not c.startswith("stats/")]
        rows.extend(pq.read_table(p, columns=cols).to_pylist())
    return rows


def _check_video(path: Path, fps: int, spans: list[tuple[int, int, int]],
                 size: tuple[int | None, int | None] = (None, None)) -> list[str]:
    """Decode the whole file: frame count, pts = i / fps, frame size, and no all-black episode.
    spans: (episode, from, to); size: (height, width) every frame must have."""
    problems = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = float(stream.time_base)
            maxima = []
            for i, frame in enumerate(container.decode(stream)):
                if abs(frame.pts * tb - i / fps) > 1e-4:
                    problems.append(f"{path.name}: frame {i} at {frame.pts * tb:.4f} s, expected {i / fps:.4f} s")
                    break
                if all(size) and (frame.height, frame.width) != size:
                    problems.append(f"{path.name}: frame {i} is {frame.width}x{frame.height}, manifest says "
                                    f"{size[1]}x{size[0]}")
                    break
                maxima.append(int(frame.to_ndarray(format="rgb24").max()))
    except (av.error.FFmpegError, OSError) as exc:
        return [f"{path}: undecodable video ({exc})"]
    end = max(stop for _, _, stop in spans)
    if len(maxima) < end:
        problems.append(f"{path}: {len(maxima)} frames, episodes need {end}")
        return problems
    for ep, start, stop in spans:
        if max(maxima[start:stop]) == 0:
            problems.append(f"{path.name}: episode {ep} has all-black frames")
    return problems


def _episode_meta(ep: dict[str, Any], height: Any, width: Any) -> dict[str, Any]:
    """The Episode metadata an episodes-table row of ours holds, as stored (no conversions: validate types)."""
    try:
        extra = json.loads(ep.get("vlc/extra") or "{}")
    except (TypeError, ValueError, RecursionError):
        extra = ep.get("vlc/extra")
    meta = {"key": ep.get("vlc/key"), "source": ep.get("vlc/source"), "dataset": ep.get("vlc/dataset"),
            "split": ep.get("vlc/split"), "caption": ep.get("vlc/caption"), "success": ep.get("success"),
            "task": ep.get("vlc/task"), "frame_steps": ep.get("vlc/frame_steps"), "num_steps": ep.get("vlc/num_steps"),
            "fps": ep.get("vlc/source_fps"), "embodiment": ep.get("vlc/embodiment"), "camera": ep.get("vlc/camera"),
            "group": ep.get("vlc/group"), "extra": extra, "num_frames": ep.get("length"), "height": height,
            "width": width}
    return {k: v for k, v in meta.items() if v is not None or k in ("caption", "group")}


def _known_files(episodes: list[dict[str, Any]]) -> set[str]:
    """The metadata and data files the episodes table points at, plus the fixed metadata files."""
    known = {fmt.INFO, fmt.STATS, fmt.TASKS}
    for ep in episodes:
        for template, prefix in ((fmt.DATA_PATH, "data"), (fmt.EPISODES_PATH, "meta/episodes")):
            chunk, file = ep.get(f"{prefix}/chunk_index"), ep.get(f"{prefix}/file_index")
            if isinstance(chunk, int) and isinstance(file, int):
                known.add(template.format(chunk_index=chunk, file_index=file))
    return known


def validate_lerobot(directory: Path, manifest: dict[str, Any], quiet: bool = False) -> list[str]:
    """Problems found (empty list: the LeRobot dataset matches its manifest)."""
    try:
        return _validate(Path(directory), manifest, quiet)
    except (pa.ArrowException, OSError) as exc:  # a damaged parquet file: one problem, not a traceback
        return [f"unreadable LeRobot metadata or data ({type(exc).__name__}: {str(exc)[:200]})"]
    except (KeyError, TypeError) as exc:
        return [f"LeRobot metadata lacks what this project writes ({type(exc).__name__}: {str(exc)[:200]})"]


def _validate(directory: Path, manifest: dict[str, Any], quiet: bool) -> list[str]:
    problems = _check_files(directory, manifest)
    if not (directory / fmt.INFO).is_file():
        return [*problems, f"{fmt.INFO}: missing (the run's finalize step did not finish: rerun it)"]
    try:
        info = safejson.load_file(directory / fmt.INFO, fmt.INFO)
    except DataError as exc:
        return [*problems, str(exc)]
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict) or not isinstance(info.get("fps"), int):
        return [*problems, f"{fmt.INFO}: not LeRobot metadata (needs features and an integer fps)"]
    if info.get("codebase_version") != fmt.CODEBASE_VERSION:
        problems.append(f"{fmt.INFO}: codebase_version {info.get('codebase_version')}, expected {fmt.CODEBASE_VERSION}")
    totals = manifest["totals"]
    if info.get("total_episodes") != totals["episodes"]:
        problems.append(f"{fmt.INFO}: {info.get('total_episodes')} episodes, manifest says {totals['episodes']}")
    if info.get("total_frames") != totals["frames"]:
        problems.append(f"{fmt.INFO}: {info.get('total_frames')} frames, manifest says {totals['frames']}")
    episodes = _read_dir(directory, fmt.EPISODES_DIR)
    referenced = sorted(rel for rel in _known_files(episodes or []) if rel.startswith("data/"))
    problems.extend(f"{rel}: missing (the episodes table points at it)" for rel in referenced
                    if not (directory / rel).is_file())
    data_paths = [directory / rel for rel in referenced if (directory / rel).is_file()]
    if episodes is None or not data_paths:
        return [*problems, "meta/episodes or data parquet files missing"]
    data = pa.concat_tables([pq.read_table(p, columns=["index", "frame_index", "timestamp"]) for p in data_paths])
    fps = int(info["fps"])
    stored = manifest.get("frames", {}).get("stored_frames")
    size = (manifest.get("frames", {}).get("height"), manifest.get("frames", {}).get("width"))
    video_keys = [k for k, ft in info["features"].items() if isinstance(ft, dict) and ft.get("dtype") == "video"]
    for k in video_keys:
        shape = info["features"][k].get("shape")
        if all(size) and (not isinstance(shape, list) or tuple(shape[:2]) != size):
            problems.append(f"{fmt.INFO}: {k} has shape {shape}, manifest says {size[0]}x{size[1]}")
    if not all(size) and video_keys and isinstance(info["features"][video_keys[0]].get("shape"), list):
        size = tuple(info["features"][video_keys[0]]["shape"][:2])
    problems.extend(unlisted_files(directory, {f["file"] for f in manifest["shards"]},
                                   DATASET_FILES | _known_files(episodes)))
    tasks = pq.read_table(directory / fmt.TASKS).to_pylist() if (directory / fmt.TASKS).is_file() else []
    task_names = {t["task_index"]: t.get("__index_level_0__") for t in tasks}
    if not tasks:
        problems.append(f"{fmt.TASKS}: missing or empty")
    if sorted(task_names) != list(range(len(task_names))) or len(task_names) != info.get("total_tasks"):
        problems.append(f"{fmt.TASKS}: task indices are not 0..{info.get('total_tasks', 0) - 1}")

    splits = fmt.parse_splits(info.get("splits", {}), len(episodes))
    keys = set()
    row = 0
    videos: dict[str, list[tuple[int, int, int]]] = {}
    for i, ep in enumerate(episodes):
        name = f"episode {i}"
        problems.extend(f"{name}: {p}" for p in metadata_problems(_episode_meta(ep, *size)))
        if ep["episode_index"] != i:
            problems.append(f"meta/episodes row {i} holds episode {ep['episode_index']}")
            break
        if ep["dataset_from_index"] != row or ep["dataset_to_index"] != row + ep["length"]:
            problems.append(f"{name}: rows {ep['dataset_from_index']}:{ep['dataset_to_index']}, expected "
                            f"{row}:{row + ep['length']}")
        row += ep["length"]
        if stored and ep["length"] != stored:
            problems.append(f"{name}: {ep['length']} frames, manifest says {stored}")
        if ep.get("vlc/split") is not None and ep["vlc/split"] != splits[i]:
            problems.append(f"{name}: split {ep['vlc/split']} outside info.json's {splits[i]} range")
        if ep.get("vlc/key") in keys:
            problems.append(f"{name}: duplicate key {ep['vlc/key']}")
        keys.add(ep.get("vlc/key"))
        if not ep["tasks"] or ep["tasks"][0] not in task_names.values():
            problems.append(f"{name}: task {ep['tasks']} not in {fmt.TASKS}")
        for k in video_keys:
            rel = info["video_path"].format(video_key=k, chunk_index=ep[f"videos/{k}/chunk_index"],
                                            file_index=ep[f"videos/{k}/file_index"])
            from_ts, to_ts = ep[f"videos/{k}/from_timestamp"], ep[f"videos/{k}/to_timestamp"]
            start = round(from_ts * fps)
            if abs(from_ts * fps - start) > 1e-3 or abs(to_ts - from_ts - ep["length"] / fps) > 1e-4:
                problems.append(f"{name}: {k} spans {from_ts:.4f}-{to_ts:.4f} s, not {ep['length']} whole frames "
                                f"at {fps} fps (the reader would return wrong frames)")
            videos.setdefault(rel, []).append((i, start, start + ep["length"]))
    if len(episodes) != totals["episodes"]:
        problems.append(f"meta/episodes holds {len(episodes)} episodes, manifest says {totals['episodes']}")
    if len(data) != info.get("total_frames"):
        problems.append(f"data parquet holds {len(data)} rows, info.json says {info.get('total_frames')}")
    index = np.asarray(data.column("index"))
    if not np.array_equal(index, np.arange(len(data))):
        problems.append("data parquet: `index` is not 0..N-1 in file order")
    frame_index = np.asarray(data.column("frame_index"), dtype=np.float64)
    ts = np.asarray(data.column("timestamp"), dtype=np.float64)
    if np.abs(ts - frame_index / fps).max(initial=0) > 1e-4:
        problems.append("data parquet: timestamps are not frame_index / fps")
    for rel, spans in tqdm(sorted(videos.items()), desc="videos", unit="file", disable=quiet):
        path = directory / rel
        if not path.is_file():
            problems.append(f"{rel}: missing")
            continue
        ordered = sorted(spans, key=lambda sp: sp[1])
        for (a, _, a_stop), (b, b_start, _) in zip(ordered, ordered[1:], strict=False):
            if b_start < a_stop:
                problems.append(f"{rel}: episodes {a} and {b} overlap in the video")
        problems.extend(_check_video(path, fps, spans, size))
    return problems
