"""Read WebDataset shards back, decoding only the frames asked for: the one tar reader of the project.

Validate, the card, the scorer, the evaluators and the trainer's stream all read tars through
`iter_tar_samples`, so sample grouping and frame order are defined once and no webdataset internals
decide what a training run sees. Tars come from anywhere, so reading is bounded (`vlcdata.core.limits`):
a member over `tar_member_bytes` (a sparse 1 GiB member in a 10 kB tar, say) is refused from its header,
before any byte of it is read, and a JPEG over `image_pixels` from its header, before it is decoded.
"""

from __future__ import annotations

import io
import tarfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from PIL import Image

from vlcdata.core import limits, safejson
from vlcdata.core.errors import DataError


def decode_jpeg(data: bytes) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data), formats=("JPEG",)) as im:
            limits.check_image(*im.size, "JPEG")
            im.load()
            return np.asarray(im.convert("RGB"))
    except DataError:
        raise
    except Exception as exc:  # PIL raises many types for bad data
        raise DataError(f"undecodable JPEG ({exc})") from None


def frame_extensions(members: dict[str, bytes]) -> list[str]:
    """The sample's frame members (`f000.jpg`, ...) in stored order."""
    return sorted(e for e in members if e.startswith("f") and e.endswith(".jpg"))


@dataclass
class TarEpisode:
    """A `StoredEpisode` of a WebDataset shard: its metadata, and its frames still encoded."""

    meta: dict[str, Any]
    encoded_frames: list[bytes]
    shard: str = ""  # the tar it came from, named in error messages

    @property
    def key(self) -> str:
        return self.meta["key"]

    @property
    def num_frames(self) -> int:
        return len(self.encoded_frames)

    def frames(self, positions: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Decode the frames at `positions` (all if None) as uint8 N x H x W x 3 (DataError naming the shard,
        the episode and the frame if one does not decode or the sizes differ)."""
        idx = range(self.num_frames) if positions is None else positions
        where = f"{self.shard}: " if self.shard else ""
        out = []
        for i in idx:
            try:
                out.append(decode_jpeg(self.encoded_frames[int(i)]))
            except DataError as exc:
                raise DataError(f"{where}episode {self.key} frame {int(i)}: {exc}") from None
            if out[-1].shape != out[0].shape:
                raise DataError(f"{where}episode {self.key} frame {int(i)} is {out[-1].shape[1]}x{out[-1].shape[0]}, "
                                f"frame {int(idx[0])} is {out[0].shape[1]}x{out[0].shape[0]}: frames of one episode "
                                "must share one size")
        return np.stack(out)


def iter_tar_samples(source: Path | str | IO[bytes], name: str | None = None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {extension: bytes}) per sample, in file order; raises DataError on a broken tar.

    `source` is a path (random access) or an open binary stream (read once, front to back: URLs, pipes).
    Members are grouped into samples by the part of their name before the first dot, as WebDataset does.
    """
    is_stream = not isinstance(source, (str, Path))
    name = name or (getattr(source, "name", "stream") if is_stream else Path(source).name)
    current: str | None = None
    members: dict[str, bytes] = {}
    max_bytes = limits.current().tar_member_bytes
    max_members = limits.current().frames_per_sample + 1  # the frames and KEY.json
    try:
        with (tarfile.open(fileobj=source, mode="r|*") if is_stream else tarfile.open(source, "r")) as tar:
            for info in tar:
                if not info.isfile():
                    continue
                if info.size > max_bytes or info.issparse():
                    raise DataError(f"{name}: member {info.name[:100]} is {'a sparse member of ' * info.issparse()}"
                                    f"{info.size} bytes, over the limit tar_member_bytes={max_bytes}")
                key, _, ext = info.name.partition(".")
                fh = tar.extractfile(info)
                data = fh.read() if fh else b""
                if len(data) != info.size:
                    raise DataError(f"{name}: member {info.name} is truncated")
                if key != current and current is not None:
                    yield current, members
                    members = {}
                current = key
                members[ext] = data
                if len(members) > max_members:  # one sample's members are held together: bound their number
                    raise DataError(f"{name}: sample {key[:100]} has more than {max_members - 1} frames, over the "
                                    f"limit frames_per_sample={max_members - 1}")
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise DataError(f"{name}: unreadable tar ({exc})") from None
    if current is not None:
        yield current, members


def parse_sample(key: str, members: dict[str, bytes], name: str) -> TarEpisode:
    """One sample's members as a TarEpisode (DataError without valid KEY.json)."""
    if "json" not in members:
        raise DataError(f"{name}: sample {key} has no {key}.json")
    meta = safejson.loads(members["json"], f"{name}: sample {key}.json")
    if not isinstance(meta, dict) or not isinstance(meta.get("key"), str):
        raise DataError(f"{name}: sample {key}.json is a JSON {type(meta).__name__}, not episode metadata")
    return TarEpisode(meta, [members[e] for e in frame_extensions(members)], name)


def iter_stored(path: Path) -> Iterator[TarEpisode]:
    """The episodes of one WebDataset shard."""
    path = Path(path)
    for key, members in iter_tar_samples(path):
        yield parse_sample(key, members, path.name)


def sample_episodes(directory: Path, manifest: dict[str, Any], n: int) -> Iterator[TarEpisode]:
    """A few episodes, successes and failures alike: the first of each shard, spread over tasks/units."""
    taken = 0
    for shard in manifest["shards"]:
        for ep in iter_stored(Path(directory) / shard["file"]):
            yield ep
            taken += 1
            if taken >= n:
                return
            break
