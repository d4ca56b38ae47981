"""Atomic, durable writes: a crash never leaves a file or a directory that looks complete.

Every file this project writes goes through `commit_file` (fsync the file, rename it into place, fsync the
directory, so the rename itself survives a power cut) and every directory that must appear whole through
`replace_dir` (one atomic exchange where the kernel offers it). Temporaries carry names only we make
(`.tmp-PID-NAME`, `.tmp-XXXXXXXX/` from `staged_dir`, `.old-PID-NAME/`), so `cleanup_tmp` removes leftovers
of a crashed run without touching anything else. `checked_path` is the one place a relative name becomes a
path under an output directory: names from data never lead outside it.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TMP_MARK = ".tmp-"
OLD_MARK = ".old-"
_OURS_FILE = re.compile(r"^\.tmp-\d+-.+$")  # tmp_path_for
_OURS_DIR = re.compile(r"^(\.tmp-[A-Za-z0-9_]{8}|\.old-\d+-.+)$")  # staged_dir (mkdtemp) / replace_dir


class UnsafePath(ValueError):
    """A name would lead outside the directory it is meant for (absolute, `..`, or through a symlink)."""


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (a rename, a new file) durable; a no-op where directories cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:  # some filesystems refuse fsync on directories; the rename is still atomic
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def make_dirs(path: Path) -> None:
    """mkdir -p, fsyncing the parent of every directory created (so the new entries survive a crash)."""
    path = Path(path)
    missing = []
    p = path
    while not p.is_dir():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            if not d.is_dir():
                raise
        fsync_dir(d.parent)


def tmp_path_for(path: Path) -> Path:
    """A sibling temporary name; `cleanup_tmp` removes leftovers of crashed runs. A stale entry of that
    name (a crashed run's file, or a planted symlink) is removed first, so writing it never follows a link."""
    tmp = Path(path).with_name(f"{TMP_MARK}{os.getpid()}-{Path(path).name}")
    if tmp.is_symlink() or tmp.is_file():
        tmp.unlink()
    return tmp


def commit_file(tmp: Path, final: Path) -> None:
    """Make a finished temporary file durable, rename it to its final name (atomic on POSIX), and make the
    rename durable."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    fsync_dir(Path(final).parent)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary sibling of `path` to write through; committed to `path` when the block succeeds.

    The file is created by whoever writes it, so it gets the usual permissions (umask), like every other file."""
    path = Path(path)
    make_dirs(path.parent)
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


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where unavailable."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _fsync_tree(root: Path) -> None:
    for top, _, files in os.walk(root, followlinks=False):
        for name in files:
            p = Path(top) / name
            if not p.is_symlink():
                with open(p, "rb") as fh:
                    os.fsync(fh.fileno())
        fsync_dir(Path(top))


def replace_dir(new: Path, target: Path) -> None:
    """Put directory `new` at `target` so that `target` is always whole: one atomic exchange where the kernel
    offers it (else two renames, with the old one kept as `.old-PID-NAME` until the new one is in place);
    the old contents are removed only after the swap is durable."""
    new, target = Path(new), Path(target)
    _fsync_tree(new)  # the new tree is durable before it becomes visible
    if target.exists() and _exchange(new, target):
        fsync_dir(target.parent)
        shutil.rmtree(new, ignore_errors=True)  # `new` now holds the old contents
        return
    old = None
    if target.exists():
        old = target.with_name(f"{OLD_MARK}{os.getpid()}-{target.name}")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
    os.replace(new, target)
    fsync_dir(target.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def staged_dir(target: Path) -> Iterator[Path]:
    """An empty directory beside `target` to fill; swapped in whole (`replace_dir`) when the block succeeds."""
    target = Path(target)
    make_dirs(target.parent)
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


def checked_path(root: Path, rel: str) -> Path:
    """`root / rel` for a relative name that must stay inside `root`: no absolute path, no `..`, and no
    symlink on the way that leads out (UnsafePath otherwise). The one gate for names that come from data."""
    parts = Path(rel).parts
    if not rel or Path(rel).is_absolute() or ".." in parts:
        raise UnsafePath(f"{rel!r} is not a plain relative path")
    path = Path(root) / rel
    real_root = os.path.realpath(root)
    real = os.path.realpath(path)
    if os.path.commonpath([real_root, real]) != real_root or real == real_root:
        raise UnsafePath(f"{rel!r} leads outside {root}")
    return path


def inside(root: Path | str, path: Path | str) -> bool:
    """Whether `path`, every symlink on the way resolved, lies inside `root` (resolved too): what a reader of
    a dataset checks before opening a file, so a symlink in the data never reads a file outside --root."""
    real_root = os.path.realpath(root)
    return os.path.commonpath([real_root, os.path.realpath(path)]) == real_root


def check_inside(root: Path | str, path: Path | str, what: str = "--root") -> None:
    """DataError when `path` leads outside `root` (a symlink in the data, see `inside`)."""
    if not inside(root, path):
        from vlcdata.core.errors import DataError

        raise DataError(f"{Path(path).name} is a symlink leading outside {what}; refused")


def is_our_temporary(path: Path) -> bool:
    """A name only this project's writers make: a `.tmp-PID-NAME` file or a staged/replaced directory."""
    name = Path(path).name
    return bool(_OURS_FILE.match(name) or _OURS_DIR.match(name))


def cleanup_tmp(root: Path) -> int:
    """Remove temporaries (our names only, see `is_our_temporary`) left inside `root` by an interrupted run;
    symlinks are never followed. Returns how many were removed."""
    n = 0
    for top, dirs, files in os.walk(root, followlinks=False):
        for name in files:
            p = Path(top) / name
            if _OURS_FILE.match(name) and not p.is_symlink():
                p.unlink(missing_ok=True)
                n += 1
        for name in list(dirs):
            p = Path(top) / name
            if _OURS_DIR.match(name) and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
                dirs.remove(name)
                n += 1
    return n
