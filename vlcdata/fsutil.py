"""Moved to `vlcdata.core.fsutil`; this name stays until the modules outside vlcdata that import it switch."""

from vlcdata.core.fsutil import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    cleanup_tmp,
    commit_file,
    replace_dir,
    sha256_file,
    staged_dir,
    tmp_path_for,
)

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_json", "atomic_write_text", "cleanup_tmp",
           "commit_file", "replace_dir", "sha256_file", "staged_dir", "tmp_path_for"]
