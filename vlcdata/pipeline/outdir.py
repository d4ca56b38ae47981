"""OUT, the one directory a job writes: what it may hold, who may write it, what `--overwrite` may delete.

- OUT is ours when `OUT/.vlcdata/run.json` is our run fingerprint (a JSON object with a `fingerprint`
  object, written by `prepare_out_dir`). Only such a directory is reopened (same fingerprint: resume) or
  emptied by `--overwrite`; a non-empty directory without it is refused whatever the options, so a typo
  in `--out` never deletes anyone's files.
- OUT must not be, lie inside, or contain an input of the job (`--root`, `--data-dir`, ...): writing there
  would mix outputs into the source, and `--overwrite` would delete it.
- One run at a time: an exclusive `flock` on `OUT/.vlcdata/lock`, held until the run ends. The kernel drops
  it when the process dies, however it dies, so a stale lock of a killed run is simply taken over.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import atomic_write_json, cleanup_tmp, fsync_dir, is_our_temporary, make_dirs
from vlcdata.core.lock import DirLock
from vlcdata.pipeline.units import STATE_DIR

RUN_FILE = "run.json"
LOCK_FILE = "lock"
RUN_TOOL = "vlcdata"


class OutLock(DirLock):
    """An exclusive lock on OUT for the whole run (see the module docstring); `release()` when done."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)
        super().__init__(self.out_dir / STATE_DIR / LOCK_FILE, out_dir, "vlcdata run")


def _real(path: str | Path) -> Path:
    return Path(os.path.realpath(os.path.expanduser(str(path))))


def check_inputs(out_dir: Path, inputs: Iterable[tuple[str, str | Path]]) -> None:
    """UserError when OUT is, lies inside, or contains an input (`(option, path)` pairs; URLs are skipped)."""
    out = _real(out_dir)
    for option, path in inputs:
        if path is None or "://" in str(path):
            continue
        root = _real(path)
        if out == root:
            raise UserError(f"--out {out_dir} is the input {option} {path}; choose an --out outside every input")
        if out.is_relative_to(root):
            raise UserError(f"--out {out_dir} lies inside the input {option} {path}; choose an --out outside "
                            "every input")
        if root.is_relative_to(out):
            raise UserError(f"--out {out_dir} contains the input {option} {path}; choose an --out outside "
                            "every input")


def read_run_file(out_dir: Path) -> dict[str, Any] | None:
    """OUT's run fingerprint record; None when there is none; UserError when there is something else there."""
    path = Path(out_dir) / STATE_DIR / RUN_FILE
    if not path.exists() and not path.is_symlink():
        return None
    if path.is_symlink() or not path.is_file():
        raise UserError(f"--out {out_dir}: {STATE_DIR}/{RUN_FILE} is not a regular file, so this is not a vlcdata "
                        "output; choose another --out")
    try:
        run = safejson.load_file(path, f"{STATE_DIR}/{RUN_FILE}")
    except DataError as exc:
        raise UserError(f"--out {out_dir} holds a damaged run fingerprint ({exc}); it cannot be resumed or "
                        "overwritten safely: move it away, or delete it yourself if it is a vlcdata output") from None
    if not isinstance(run, dict) or not isinstance(run.get("fingerprint"), dict) or \
            run.get("tool", RUN_TOOL) != RUN_TOOL:
        raise UserError(f"--out {out_dir}: {STATE_DIR}/{RUN_FILE} is not a vlcdata run fingerprint; choose another "
                        "--out, or delete the directory yourself")
    return run


def _holds_data(out_dir: Path) -> bool:
    """Anything in OUT besides a state dir holding only a lock and our temporaries: what a run killed before
    its fingerprint was written leaves behind."""
    for entry in out_dir.iterdir():
        if entry.name != STATE_DIR or entry.is_symlink() or not entry.is_dir():
            return True
        if any(p.name != LOCK_FILE and not (p.is_file() and is_our_temporary(p)) for p in entry.iterdir()):
            return True
    return False


def _empty_ours(out_dir: Path) -> None:
    """Remove everything in OUT but the lock we hold; symlinks are removed, never followed."""
    for entry in out_dir.iterdir():
        if entry.name == STATE_DIR and entry.is_dir() and not entry.is_symlink():
            for inner in entry.iterdir():
                if inner.name != LOCK_FILE:
                    _remove(inner)
            continue
        _remove(entry)
    fsync_dir(out_dir)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def _refuse_symlinks(out_dir: Path) -> None:
    """A run never writes a symlink into OUT; one there (`data/` pointing elsewhere) would make the resumed run
    read or write outside OUT. UserError naming it (--overwrite removes symlinks without following them)."""
    for top, dirs, files in os.walk(out_dir, followlinks=False):
        for name in [*dirs, *files]:
            p = Path(top) / name
            if p.is_symlink():
                raise UserError(f"--out {out_dir}: {p.relative_to(out_dir)} is a symlink, which no vlcdata run "
                                "writes; remove it (or rerun with --overwrite) to go on")


def _differs(previous: dict[str, Any], fingerprint: dict[str, Any]) -> list[str]:
    return sorted(k for k in set(previous) | set(fingerprint) if previous.get(k) != fingerprint.get(k))


def prepare_out_dir(out_dir: Path, fingerprint: dict[str, Any], overwrite: bool = False,
                    inputs: Iterable[tuple[str, str | Path]] = ()) -> OutLock:
    """Create or reopen OUT for this job and lock it; refuse a directory that holds anything not ours.

    Returns the held lock (release it when the run ends)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} exists and is not a directory")
    check_inputs(out_dir, inputs)
    if (out_dir / STATE_DIR).is_symlink():
        raise UserError(f"--out {out_dir}: {STATE_DIR} is a symlink, so this is not a vlcdata output; choose "
                        "another --out")
    try:
        existing = out_dir.is_dir() and _holds_data(out_dir)
        run = read_run_file(out_dir) if existing else None
        if existing and run is None:
            what = "refusing --overwrite: " if overwrite else ""
            raise UserError(f"{what}--out {out_dir} is not empty and holds no vlcdata run fingerprint "
                            f"({STATE_DIR}/{RUN_FILE}), so it may hold your files; choose a new directory")
        make_dirs(out_dir / STATE_DIR)
        lock = OutLock(out_dir)
    except PermissionError:
        raise UserError(f"--out {out_dir} is not writable") from None
    except OSError as exc:
        raise UserError(f"--out {out_dir}: {exc.strerror}") from None
    try:
        if run is not None:
            run = read_run_file(out_dir)  # again, under the lock
        if run is not None and not overwrite and run["fingerprint"] != fingerprint:
            raise UserError(f"--out {out_dir} holds a different dataset (differs in: "
                            f"{', '.join(_differs(run['fingerprint'], fingerprint))}); use a new --out, or "
                            "--overwrite to replace it")
        if run is not None and not overwrite:
            _refuse_symlinks(out_dir)
        if run is not None and overwrite:
            _empty_ours(out_dir)
        atomic_write_json(out_dir / STATE_DIR / RUN_FILE, {"tool": RUN_TOOL, "fingerprint": fingerprint})
        cleanup_tmp(out_dir)
    except PermissionError:
        lock.release()
        raise UserError(f"--out {out_dir} is not writable") from None
    except OSError as exc:
        lock.release()
        raise UserError(f"--out {out_dir}: {exc.strerror}") from None
    except BaseException:
        lock.release()
        raise
    return lock
