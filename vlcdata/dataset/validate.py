"""Check a dataset directory against its manifest: every file, checksum, count and frame (per its format)."""

from __future__ import annotations

from pathlib import Path

from vlcdata.core import limits as limits_mod
from vlcdata.dataset.manifest import read_manifest
from vlcdata.formats import get_format


def validate_dataset(directory: Path, quiet: bool = False, limits: limits_mod.Limits | None = None) -> list[str]:
    """Problems found (empty list: the directory matches its manifest), reading within `limits`."""
    directory = Path(directory)
    with limits_mod.use(limits):
        manifest = read_manifest(directory)
        return get_format(manifest["storage"]).validate(directory, manifest, quiet)
