"""LeRobot on-disk layout (codebase v3.0, and the v2.x paths the reader also understands).

Only names and small helpers live here so the writer, reader and validator agree on one layout.
"""

from __future__ import annotations

import re
from typing import Any

from vlcdata.core.errors import UserError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk directory, as LeRobot
DATA_FILE_SIZE_MB = 100
VIDEO_FILE_SIZE_MB = 200
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
DEFAULT_VIDEO_KEY = "observation.image"  # LeRobot's name for a dataset's single camera (e.g. lerobot/pusht)
STAGING_DIR = ".vlcdata/lerobot"  # per-unit episode records, merged by the sink's finalize

# Required per-frame columns (LeRobot DEFAULT_FEATURES) and this project's extra per-frame columns.
REQUIRED_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
VLC_FRAME_FEATURES: dict[str, dict[str, Any]] = {
    "frame_step": {"dtype": "int64", "shape": [1], "names": None},  # original step of this stored frame
    "success": {"dtype": "bool", "shape": [1], "names": None},  # the episode's outcome, on every frame
    "negative": {"dtype": "bool", "shape": [1], "names": None},  # caption-less: use only as a negative
}

VECTOR_FEATURES = {"action": "action", "state": "observation.state"}  # Episode field -> LeRobot feature name


def chunk_file(index: int, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """(chunk_index, file_index) of the index-th file of a kind."""
    return index // chunks_size, index % chunks_size


def video_rel_path(video_key: str, file_number: int, template: str = VIDEO_PATH) -> str:
    chunk, file = chunk_file(file_number)
    return template.format(video_key=video_key, chunk_index=chunk, file_index=file)


def version_tuple(version: str) -> tuple[int, ...]:
    """'v2.1' -> (2, 1)."""
    return tuple(int(p) for p in version.lstrip("v").split(".") if p.isdigit())


SPLIT_NAME = re.compile(r"[A-Za-z0-9_-]+")


def parse_splits(splits: dict[str, Any], total: int, where: str = INFO) -> list[str]:
    """Split name of every episode from {"train": "0:40", "val": "40:50"}; episodes outside every range are
    train, ranges past the last episode are clipped (real datasets write "0:100" for 5 episodes)."""
    out = ["train"] * total
    for name, rng in (splits or {}).items():
        start, sep, stop = str(rng).partition(":")
        try:
            a, b = int(start or 0), int(stop or total)
        except ValueError:
            raise UserError(f"{where}: split {name!r} range {rng!r} is not START:STOP") from None
        if not sep or a < 0 or b < a:
            raise UserError(f"{where}: split {name!r} range {rng!r} is not START:STOP")
        if not SPLIT_NAME.fullmatch(str(name)):
            raise UserError(f"{where}: split name {name!r} must be letters, digits, _ or -")
        for i in range(a, min(b, total)):
            out[i] = str(name)
    return out
