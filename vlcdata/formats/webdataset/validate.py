"""Check a WebDataset dataset against its manifest: every shard's size and checksum, episode counts, frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm import tqdm

from vlcdata.core.errors import DataError
from vlcdata.formats.base import file_problems
from vlcdata.formats.webdataset.reader import iter_stored


def _check_shard(path: Path, expected: dict[str, Any], stored_frames: int | None) -> list[str]:
    problems = []
    n = 0
    try:
        for ep in iter_stored(path):
            n += 1
            if stored_frames and ep.num_frames != stored_frames:
                problems.append(f"{path.name}: {ep.key} has {ep.num_frames} frames, manifest says {stored_frames}")
            frames = ep.frames()
            if frames.max() == 0:
                problems.append(f"{path.name}: {ep.key} has all-black frames")
    except DataError as exc:
        return [str(exc)]
    if n != expected["episodes"]:
        problems.append(f"{path.name}: {n} episodes, manifest says {expected['episodes']}")
    return problems


def validate_webdataset(directory: Path, manifest: dict[str, Any], quiet: bool = False) -> list[str]:
    """Problems found (empty list: the shards match the manifest)."""
    directory = Path(directory)
    problems: list[str] = []
    stored_frames = manifest.get("frames", {}).get("stored_frames")
    total = 0
    for shard in tqdm(manifest["shards"], desc="shards", unit="shard", disable=quiet):
        path = directory / shard["file"]
        problems.extend(file_problems(directory, shard))
        if not path.is_file():
            continue
        problems.extend(_check_shard(path, shard, stored_frames))
        total += shard["episodes"]
    if total != manifest["totals"]["episodes"]:
        problems.append(f"shards hold {total} episodes, manifest totals say {manifest['totals']['episodes']}")
    return problems
