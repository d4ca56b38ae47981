"""Cheap checks on a LeRobot dataset's files before the expensive read (issue 24): a parquet file's row
count from its footer, a video's frame size from its stream header, and where a symlink in the dataset
leads. Each is a DataError (or UserError for metadata) naming the file, with nothing decompressed yet.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from vlcdata.core import lfs, limits
from vlcdata.core.errors import DataError
from vlcdata.core.fsutil import inside


def parquet_rows(path: Path, most: int | None = None, what: str = "rows") -> int:
    """Rows of a parquet file from its footer (nothing decompressed); DataError past `most` (the declared
    count, when there is one) or past `parquet_rows`: a 46 kB file can declare 10^7 rows of one repeated value."""
    cap = limits.current().parquet_rows
    try:
        n = int(pq.ParquetFile(path).metadata.num_rows)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(lfs.pointer_hint(Path(path)) or f"{Path(path).name}: unreadable parquet ({type(exc).__name__})"
                        ) from None
    if n > cap:
        raise DataError(f"{Path(path).name}: {n} rows, over the limit parquet_rows={cap}")
    if most is not None and n > most:
        raise DataError(f"{Path(path).name}: {n} rows, more than the {most} {what} its metadata declares")
    return n


def allowed_root(root: Path) -> Path:
    """What a dataset's files may resolve into: the dataset root; for a Hugging Face Hub snapshot (whose files
    are the hub client's own symlinks into `../../blobs`), the repo's cache folder."""
    root = Path(root)
    if root.parent.name == "snapshots" and (root.parent.parent / "blobs").is_dir():
        return root.parent.parent
    return root


def check_file(root: Path, path: Path) -> Path:
    """`path`, unless a symlink leads it outside `allowed_root(root)` (DataError: never read outside --root)."""
    if not inside(allowed_root(root), path):
        raise DataError(f"{Path(path).name} is a symlink leading outside the dataset root; refused")
    return path


def check_video_size(name: str, width: int, height: int, declared: list | tuple | None) -> None:
    """A video stream's frame size, from its header: within `image_pixels` and equal to the declared shape,
    [height, width, channels] or channels first (an 8192x8192 stream declared 24x40 is refused before one
    frame is decoded)."""
    limits.check_image(width, height, f"{name}: video")
    if not declared or len(declared) < 2:
        return
    shape = tuple(declared)
    if (height, width) not in (shape[:2], shape[1:3]):
        raise DataError(f"{name}: video frames are {width}x{height}, info.json declares shape {list(shape)}")
