"""Check a WebDataset dataset against its manifest, strictly: what a trainer would read must be exactly what
the manifest lists.

Per shard: size and checksum; every member a regular file named `KEY.json` or `KEY.fNNN.jpg` within the
member-size limit; every sample's KEY.json an Episode record (`core.schema`) whose key, split, frame count
and frame size agree with the tar and the manifest; every frame decodes, at the manifest's size. Beside
the shards: no file the manifest does not list (a stray `{split}-*.tar` would be globbed by the trainer).
"""

from __future__ import annotations

import io
import re
import tarfile
from pathlib import Path
from typing import Any

from PIL import Image
from tqdm import tqdm

from vlcdata.core import limits
from vlcdata.core.episode import MAX_KEY
from vlcdata.core.errors import DataError
from vlcdata.core.schema import metadata_problems
from vlcdata.formats.base import file_problems, unlisted_files
from vlcdata.formats.webdataset.reader import TarEpisode, iter_tar_samples, parse_sample

_MEMBER = re.compile(rf"^[A-Za-z0-9_\-]{{1,{MAX_KEY}}}\.(json|f\d{{3,}}\.jpg)$")


def _member_problems(path: Path) -> list[str]:
    """Headers only (no member data is read): types, names, sizes, duplicates."""
    problems, seen = [], set()
    max_bytes = limits.current().tar_member_bytes
    try:
        with tarfile.open(path, "r") as tar:
            for info in tar:
                name = info.name[:120]
                if not info.isfile() or info.issparse():
                    problems.append(f"{path.name}: member {name} is not a regular file")
                elif info.size > max_bytes:
                    problems.append(f"{path.name}: member {name} is {info.size} bytes, over the limit "
                                    f"tar_member_bytes={max_bytes}")
                if not _MEMBER.match(info.name):
                    problems.append(f"{path.name}: member {name} is not named KEY.json or KEY.fNNN.jpg")
                if info.name in seen:
                    problems.append(f"{path.name}: member {name} appears twice")
                seen.add(info.name)
    except (tarfile.TarError, EOFError, OSError) as exc:
        return [f"{path.name}: unreadable tar ({exc})"]
    return problems


def _header_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's header, nothing decoded; None when PIL cannot read the header."""
    try:
        with Image.open(io.BytesIO(data), formats=("JPEG",)) as im:
            return im.size[1], im.size[0]
    except Exception:  # PIL raises many types for bad data; decoding then says what is wrong
        return None


def _frame_problems(ep: TarEpisode, name: str, size: tuple[int, int] | None) -> list[str]:
    """Every frame's header size first, against `image_pixels`, frame 0 and the manifest (a 4096x4096 frame is
    refused unread), then each frame decoded on its own, never the episode at once: peak memory is one frame."""
    first: tuple[int, int] | None = None
    for i, data in enumerate(ep.encoded_frames):
        got = _header_size(data)
        if got is None:  # decoding says what is wrong with it
            break
        try:
            limits.check_image(got[1], got[0], "JPEG")
        except DataError as exc:
            return [f"{ep.shard}: episode {ep.key} frame {i}: {exc}"]
        first = first or got
        if got != first:
            return [f"{ep.shard}: episode {ep.key} frame {i} is {got[1]}x{got[0]}, frame 0 is {first[1]}x{first[0]}: "
                    "frames of one episode must share one size"]
        if i == 0 and size is not None and got != size:
            return [f"{name}: frames are {got[1]}x{got[0]}, manifest says {size[1]}x{size[0]}"]
    lit = False
    shape: tuple[int, ...] | None = None
    for i in range(ep.num_frames):
        try:
            frame = ep.frames([i])[0]
        except DataError as exc:
            return [str(exc)]
        shape = shape or frame.shape
        if frame.shape != shape:
            return [f"{ep.shard}: episode {ep.key} frame {i} is {frame.shape[1]}x{frame.shape[0]}, frame 0 is "
                    f"{shape[1]}x{shape[0]}: frames of one episode must share one size"]
        if i == 0 and size is not None and frame.shape[:2] != size:
            return [f"{name}: frames are {frame.shape[1]}x{frame.shape[0]}, manifest says {size[1]}x{size[0]}"]
        lit = lit or bool(frame.max())
    return [] if lit else [f"{name}: all-black frames"]


def _check_shard(path: Path, expected: dict[str, Any], frames_info: dict[str, Any],
                 keys: dict[str, str]) -> list[str]:
    problems = _member_problems(path)
    if problems:
        return problems
    stored = frames_info.get("stored_frames")
    size = (frames_info.get("height"), frames_info.get("width"))
    n = 0
    try:
        for member_key, members in iter_tar_samples(path):
            n += 1
            name = f"{path.name}: episode {member_key}"
            try:
                ep = parse_sample(member_key, members, path.name)
            except DataError as exc:
                problems.append(str(exc))
                continue
            bad = metadata_problems(ep.meta)
            if not bad and ep.meta["key"] != member_key:
                bad = [f"its KEY.json says key {ep.meta['key']}"]
            if bad:
                problems.extend(f"{name}: {p}" for p in bad)
                continue
            meta = ep.meta
            if meta["key"] in keys:
                problems.append(f"{name}: also in {keys[meta['key']]} (a duplicated episode)")
            keys.setdefault(meta["key"], path.name)
            if expected.get("split") is not None and meta["split"] != expected["split"]:
                problems.append(f"{name}: split {meta['split']} in a shard of split {expected['split']}")
            if meta["num_frames"] != ep.num_frames:
                problems.append(f"{name}: {ep.num_frames} frame members, its metadata says {meta['num_frames']}")
            if stored and ep.num_frames != stored:
                problems.append(f"{name}: {ep.num_frames} frames, manifest says {stored}")
            sized = not all(size) or (meta["height"], meta["width"]) == size
            if not sized:
                problems.append(f"{name}: metadata says {meta['width']}x{meta['height']}, manifest says "
                                f"{size[1]}x{size[0]}")
            problems.extend(_frame_problems(ep, name, size if sized and all(size) else None))
    except DataError as exc:
        return [*problems, str(exc)]
    if n != expected["episodes"]:
        problems.append(f"{path.name}: {n} episodes, manifest says {expected['episodes']}")
    return problems


def validate_webdataset(directory: Path, manifest: dict[str, Any], quiet: bool = False) -> list[str]:
    """Problems found (empty list: the shards match the manifest)."""
    directory = Path(directory)
    problems: list[str] = unlisted_files(directory, {s["file"] for s in manifest["shards"]})
    frames_info = manifest.get("frames", {})
    keys: dict[str, str] = {}
    total = 0
    for shard in tqdm(manifest["shards"], desc="shards", unit="shard", disable=quiet):
        path = directory / shard["file"]
        problems.extend(file_problems(directory, shard))
        if not path.is_file():
            continue
        problems.extend(_check_shard(path, shard, frames_info, keys))
        total += shard["episodes"]
    if total != manifest["totals"]["episodes"]:
        problems.append(f"shards hold {total} episodes, manifest totals say {manifest['totals']['episodes']}")
    return problems
