"""Read stored episodes back (validate, card, scorer, evaluators), decoding only the frames asked for.

`iter_stored(path)` yields `StoredEpisode`s from a WebDataset shard; the LeRobot format has its own
reader in `vlcdata.lerobot.reader` with the same `StoredEpisode` shape.
"""

from __future__ import annotations

import io
import json
import tarfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from vlcdata.errors import DataError


def decode_jpeg(data: bytes) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            return np.asarray(im.convert("RGB"))
    except Exception as exc:  # PIL raises many types for bad data
        raise DataError(f"undecodable JPEG ({exc})") from None


@dataclass
class StoredEpisode:
    """An episode as stored: its metadata, and its frames still encoded."""

    meta: dict[str, Any]
    encoded_frames: list[bytes]

    @property
    def key(self) -> str:
        return self.meta["key"]

    @property
    def num_frames(self) -> int:
        return len(self.encoded_frames)

    def frames(self, positions: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Decode the frames at `positions` (all if None) as uint8 N x H x W x 3."""
        idx = range(self.num_frames) if positions is None else positions
        return np.stack([decode_jpeg(self.encoded_frames[int(i)]) for i in idx])


def iter_tar_samples(path: Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {extension: bytes}) per sample, in file order; raises DataError on a broken tar."""
    current: str | None = None
    members: dict[str, bytes] = {}
    try:
        with tarfile.open(path, "r") as tar:
            for info in tar:
                if not info.isfile():
                    continue
                key, _, ext = info.name.partition(".")
                fh = tar.extractfile(info)
                data = fh.read() if fh else b""
                if len(data) != info.size:
                    raise DataError(f"{path.name}: member {info.name} is truncated")
                if key != current and current is not None:
                    yield current, members
                    members = {}
                current = key
                members[ext] = data
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise DataError(f"{path.name}: unreadable tar ({exc})") from None
    if current is not None:
        yield current, members


def iter_stored(path: Path) -> Iterator[StoredEpisode]:
    """StoredEpisodes of one WebDataset shard."""
    for key, members in iter_tar_samples(Path(path)):
        if "json" not in members:
            raise DataError(f"{Path(path).name}: sample {key} has no {key}.json")
        try:
            meta = json.loads(members["json"])
        except json.JSONDecodeError:
            raise DataError(f"{Path(path).name}: sample {key} has invalid JSON metadata") from None
        frame_exts = sorted(e for e in members if e.startswith("f") and e.endswith(".jpg"))
        yield StoredEpisode(meta, [members[e] for e in frame_exts])
