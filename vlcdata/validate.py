"""Check a dataset directory against its manifest: every file, checksum, count and frame."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from vlcdata.errors import DataError
from vlcdata.fsutil import sha256_file
from vlcdata.manifest import read_manifest
from vlcdata.readers import iter_stored


def _check_webdataset_shard(path: Path, expected: dict, stored_frames: int | None) -> list[str]:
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


def validate_dataset(directory: Path, quiet: bool = False) -> list[str]:
    """Problems found (empty list: the directory matches its manifest)."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    if manifest["storage"] == "lerobot":
        from vlcdata.lerobot.validate import validate_lerobot

        return validate_lerobot(directory, manifest, quiet=quiet)
    problems: list[str] = []
    stored_frames = manifest.get("frames", {}).get("stored_frames")
    total = 0
    for shard in tqdm(manifest["shards"], desc="shards", unit="shard", disable=quiet):
        path = directory / shard["file"]
        if not path.is_file():
            problems.append(f"{shard['file']}: missing")
            continue
        if path.stat().st_size != shard["bytes"]:
            problems.append(f"{shard['file']}: {path.stat().st_size} bytes, manifest says {shard['bytes']}")
        if sha256_file(path) != shard["sha256"]:
            problems.append(f"{shard['file']}: sha256 mismatch (corrupted or modified)")
        problems.extend(_check_webdataset_shard(path, shard, stored_frames))
        total += shard["episodes"]
    if total != manifest["totals"]["episodes"]:
        problems.append(f"shards hold {total} episodes, manifest totals say {manifest['totals']['episodes']}")
    return problems
