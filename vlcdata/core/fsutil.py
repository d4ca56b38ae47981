"""Atomic writes: a crash never leaves a file or a directory that looks complete.

Every file this project writes goes through `commit_file` (fsync, then rename into place) and every
directory that must appear whole through `replace_dir`; crash-safety changes (directory fsyncs, stale
temporaries, a one-rename swap) belong in these two functions.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TMP_MARK = ".tmp-"


def tmp_path_for(path: Path) -> Path:
    """A sibling temporary name; `cleanup_tmp` removes leftovers of crashed runs."""
    return path.with_name(f"{TMP_MARK}{os.getpid()}-{path.name}")


def commit_file(tmp: Path, final: Path) -> None:
    """Make a finished temporary file durable, then rename it to its final name (atomic on POSIX)."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary sibling of `path` to write through; committed to `path` when the block succeeds.

    The file is created by whoever writes it, so it gets the usual permissions (umask), like every other file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    try:
        yield tmp
        commit_file(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def replace_dir(new: Path, target: Path) -> None:
    """Put directory `new` at `target`; an old `target` is removed only after the new one is in place."""
    old = None
    if target.exists():
        old = target.with_name(f".old-{os.getpid()}-{target.name}")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
    os.replace(new, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def staged_dir(target: Path) -> Iterator[Path]:
    """An empty directory beside `target` to fill; swapped in whole (`replace_dir`) when the block succeeds."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=TMP_MARK, dir=target.parent))
    try:
        yield tmp
        replace_dir(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def cleanup_tmp(root: Path) -> int:
    """Remove temporary files left by an interrupted run; returns how many."""
    n = 0
    for p in root.rglob(f"{TMP_MARK}*"):
        if p.is_file():
            p.unlink()
            n += 1
    return n
