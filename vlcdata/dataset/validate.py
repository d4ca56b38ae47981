"""Check a dataset directory against its manifest: every file, checksum, count and frame (per its format)."""

from __future__ import annotations

from pathlib import Path

from vlcdata.dataset.manifest import read_manifest
from vlcdata.formats import get_format


def validate_dataset(directory: Path, quiet: bool = False) -> list[str]:
    """Problems found (empty list: the directory matches its manifest)."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    return get_format(manifest["storage"]).validate(directory, manifest, quiet)
