"""Git LFS pointer files: what a dataset cloned without git-lfs holds in place of its large files.

A pointer is a small text file starting with `version https://git-lfs.github.com/spec/v1`. Read as JSON,
parquet or MP4 it fails with an error that names the wrong cause ("not valid JSON", "ArrowInvalid",
"Invalid data found"); readers ask `pointer_hint` first so the user is told the fix.
"""

from __future__ import annotations

from pathlib import Path

SIGNATURE = b"version https://git-lfs.github.com/spec/"
MAX_POINTER_BYTES = 1024  # the spec's pointers are ~130 bytes; anything larger is a real file


def is_pointer(path: Path) -> bool:
    """Whether the file is a Git LFS pointer (False when it cannot be read)."""
    try:
        path = Path(path)
        if path.stat().st_size > MAX_POINTER_BYTES:
            return False
        with path.open("rb") as f:
            return f.read(len(SIGNATURE)) == SIGNATURE
    except OSError:
        return False


def pointer_message(path: Path, root: Path | None = None) -> str:
    where = f" in {root}" if root is not None else ""
    return f"{path}: this is a Git LFS pointer, not the file: run `git lfs pull`{where}"


def pointer_hint(path: Path, root: Path | None = None) -> str | None:
    """The pointer message when `path` is a pointer, else None."""
    return pointer_message(path, root) if is_pointer(path) else None
