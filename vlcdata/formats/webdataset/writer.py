"""WebDataset writer: `{split}-{unit:06d}.tar`, one sample per episode (KEY.json + KEY.fNNN.jpg).

Tars are byte-reproducible: fixed member order, mtime 0, no user names, deterministic JPEG encoding.
Each tar is written under a temporary name and renamed when complete. Split and key come from data, so
both are checked against safe patterns and the shard path must lie under OUT (`checked_path`) before
anything of an episode is written; an unsafe one is a DataError, and the pipeline rejects that episode.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from vlcdata.core.episode import SAFE_KEY, Episode, check_name
from vlcdata.core.errors import DataError
from vlcdata.core.fsutil import UnsafePath, checked_path, commit_file, sha256_file, tmp_path_for
from vlcdata.formats.webdataset.schema import json_type, merge_types

JPEG_QUALITY = 95
USTAR_NAME = 100  # the longest member name a USTAR tar holds without extensions


def shard_name(split: str, unit_index: int) -> str:
    return f"{split}-{unit_index:06d}.tar"


def frame_member(key: str, i: int) -> str:
    """The tar member of stored frame i (readers sort `fNNN.jpg` extensions back into frame order)."""
    return f"{key}.f{i:03d}.jpg"


def encode_jpeg(frame: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=quality, subsampling=0, optimize=False)
    return buf.getvalue()


def _add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    tar.addfile(info, io.BytesIO(data))


class _SplitTar:
    def __init__(self, final: Path) -> None:
        self.final = final
        self.tmp = tmp_path_for(final)
        self.tar = tarfile.open(self.tmp, "w", format=tarfile.USTAR_FORMAT)
        self.episodes = 0
        self.extra_types: object = "null"  # JSON types of the samples' `extra` (the card declares them)

    def add(self, episode: Episode, quality: int) -> None:
        metadata = episode.metadata()
        self.extra_types = merge_types(self.extra_types, json_type(metadata["extra"]))
        meta = json.dumps(metadata, sort_keys=True).encode()
        _add_member(self.tar, f"{episode.key}.json", meta)
        encoded = getattr(episode, "encoded_frames", None)  # a stored episode copied as is (merge, split)
        for i, jpeg in enumerate(encoded if encoded is not None else (encode_jpeg(f, quality) for f in episode.frames)):
            _add_member(self.tar, frame_member(episode.key, i), jpeg)
        self.episodes += 1

    def close(self) -> dict[str, Any]:
        self.tar.close()
        commit_file(self.tmp, self.final)
        return {
            "file": self.final.name,
            "sha256": sha256_file(self.final),
            "bytes": self.final.stat().st_size,
            "episodes": self.episodes,
            "extra_types": self.extra_types,
        }

    def abort(self) -> None:
        try:
            self.tar.close()
        finally:
            self.tmp.unlink(missing_ok=True)


class WebDatasetUnit:
    """Writes one work unit's episodes: one tar per split it touches."""

    def __init__(self, out_dir: Path, unit_index: int, quality: int) -> None:
        self.out_dir, self.unit_index, self.quality = out_dir, unit_index, quality
        self.tars: dict[str, _SplitTar] = {}

    def write(self, episode: Episode) -> None:
        check_name(episode.key, "key", SAFE_KEY)
        check_name(episode.split, f"{episode.key}: split")
        if len(frame_member(episode.key, episode.num_frames - 1)) > USTAR_NAME:
            raise DataError(f"{episode.key}: member names would exceed the {USTAR_NAME} characters of a tar")
        tar = self.tars.get(episode.split)
        if tar is None:
            try:
                path = checked_path(self.out_dir, shard_name(episode.split, self.unit_index))
            except UnsafePath as exc:
                raise DataError(f"{episode.key}: shard path {exc}") from None
            tar = self.tars[episode.split] = _SplitTar(path)
        tar.add(episode, self.quality)

    def commit(self) -> list[dict[str, Any]]:
        return [{"split": split, **tar.close()} for split, tar in sorted(self.tars.items())]

    def abort(self) -> None:
        for tar in self.tars.values():
            tar.abort()


class WebDatasetSink:
    name = "webdataset"

    def __init__(self, jpeg_quality: int = JPEG_QUALITY) -> None:
        self.quality = jpeg_quality

    def open_unit(self, out_dir: Path, unit_index: int) -> WebDatasetUnit:
        return WebDatasetUnit(out_dir, unit_index, self.quality)

    def finalize(self, out_dir: Path, records: list[dict[str, Any]]) -> None:
        """Nothing to merge: the manifest (written by the pipeline) lists the tars."""
