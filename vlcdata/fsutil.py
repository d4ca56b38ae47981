"""Atomic file writes: a crash never leaves a file that looks complete."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

TMP_MARK = ".tmp-"


def tmp_path_for(path: Path) -> Path:
    """A sibling temporary name; `cleanup_tmp` removes leftovers of crashed runs."""
    return path.with_name(f"{TMP_MARK}{os.getpid()}-{path.name}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=TMP_MARK, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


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
