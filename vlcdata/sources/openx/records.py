"""TFRecord framing, checked here before TensorFlow reads a file: a record's length header is data.

TensorFlow allocates whatever a record's 8-byte length claims before it reads the record (and before any
CRC of the data): a 76-byte file claiming 2^40 bytes, with a valid header CRC, segfaults the process.
`good_records` walks the headers itself (12 bytes read per record, the payloads skipped with a seek) and
says how many leading records are framed sanely: each length within the bytes left in the file and within
`record_bytes`. The reader then reads only those, and the rest of the file is one rejected item.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, BinaryIO

from vlcdata.core import limits

HEADER = 12  # uint64 length + uint32 masked CRC of the length
FOOTER = 4  # uint32 masked CRC of the data


@dataclass(frozen=True)
class Framing:
    records: int  # leading records whose headers are sane
    problem: str | None  # why the record after them cannot be read (None: the file ends cleanly)


def _open(path: str) -> tuple[BinaryIO, int]:
    if "://" in path:  # gs:// and friends: TensorFlow's file system, imported only then
        import tensorflow as tf

        fh: Any = tf.io.gfile.GFile(path, "rb")
        return fh, int(tf.io.gfile.stat(path).length)
    fh = open(path, "rb")  # noqa: SIM115 (closed by the caller)
    return fh, int(fh.seek(0, 2))


def good_records(path: str) -> Framing:
    """How many leading records of a TFRecord file TensorFlow may read safely (see the module docstring)."""
    cap = limits.current().record_bytes
    fh, size = _open(path)
    try:
        pos = n = 0
        while pos < size:
            fh.seek(pos)
            head = fh.read(HEADER)
            if len(head) < HEADER:
                return Framing(n, f"record {n} has a torn header ({size - pos} bytes left)")
            (length,) = struct.unpack("<Q", head[:8])
            left = size - pos - HEADER - FOOTER
            if length > cap:
                return Framing(n, f"record {n} claims {length} bytes, over the limit record_bytes={cap}")
            if length > left:
                return Framing(n, f"record {n} claims {length} bytes, but the file has {max(left, 0)} left")
            pos += HEADER + length + FOOTER
            n += 1
        return Framing(n, None)
    finally:
        fh.close()
