"""One run per output directory: an exclusive flock the kernel drops when the holder dies, however it dies."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import Any

from vlcdata.core.errors import UserError


class DirLock:
    """An exclusive, non-blocking flock on `path` for the whole run; a killed run's lock is simply taken over.
    The file holds the holder's pid, for the message the next run prints. `release()` when done."""

    def __init__(self, path: Path, out_dir: Path, holder: str) -> None:
        self.fd: int | None = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(self.fd, 32, 0).decode(errors="replace").strip() or "unknown"
            self.release()
            raise UserError(f"--out {out_dir} is being written by another {holder} (pid {pid}); wait for it to "
                            "finish or choose another --out") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock
            self.fd = None

    def __enter__(self) -> DirLock:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()
