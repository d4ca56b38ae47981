"""A local shard's samples without tarfile's per-member Python work (the loader's hot path).

`tarfile` builds a TarInfo per member, parsing every header field in Python: about 40 us a member, 2-4 ms per
sample of 48 JPEGs, as much as decoding the 12 that are used. Shards the project writes are plain ustar
(regular files, short names), so this reads the file through a memory map and takes from each 512-byte header
only what a sample needs (name, size, type, checksum). Anything else (pax or GNU extension headers, base-256
sizes, sparse members, a bad checksum, a truncated member) falls back, for the whole shard, to the project's
reader (`vlcdata.formats.webdataset.reader.iter_tar_samples`), which gives the same samples and its errors.

`shard_samples(url)` is the one entry for a shard of any kind: a local path through this scanner, a URL or
`pipe:` through webdataset's public `gopen` and the project's tar reader.
"""

from __future__ import annotations

import mmap
import os
from collections.abc import Iterator
from pathlib import Path

from vlcdata.core import limits
from vlcdata.core.errors import DataError
from vlcdata.formats.webdataset.reader import iter_tar_samples

BLOCK = 512
_REGULAR = (b"0", b"\0")
_SKIPPED = (b"1", b"2", b"3", b"4", b"5", b"6", b"7")  # links, devices, directories, FIFOs: not files


class _Unusual(Exception):
    """A header this scanner does not handle: read the shard with the full reader instead."""


def _octal(field: bytes) -> int:
    if field[:1] and field[0] & 0x80:
        raise _Unusual  # base-256 size
    digits = field.split(b"\0", 1)[0].strip()
    return int(digits, 8) if digits else 0


def _scan(buf: mmap.mmap | bytes, name: str, max_bytes: int) -> list[tuple[str, int, int]]:
    """(member name, data offset, size) of every regular member, in file order."""
    out: list[tuple[str, int, int]] = []
    pos, end = 0, len(buf)
    while pos + BLOCK <= end:
        hdr = buf[pos : pos + BLOCK]
        if hdr.count(0) == BLOCK:
            return out  # end-of-archive marker
        stored = _octal(hdr[148:156])
        if stored != sum(hdr[:148]) + 256 + sum(hdr[156:]):
            raise _Unusual  # a checksum tarfile would judge (signed sums, or a broken header)
        kind = hdr[156:157]
        size = _octal(hdr[124:136])
        data = pos + BLOCK
        if kind in _REGULAR:
            member = hdr[0:100].split(b"\0", 1)[0]
            if hdr[257:262] == b"ustar" and hdr[345:346] not in (b"\0", b""):
                member = hdr[345:500].split(b"\0", 1)[0] + b"/" + member
            if size > max_bytes:
                raise DataError(f"{name}: member {member[:100].decode('utf-8', 'replace')} is {size} bytes, over "
                                f"the limit tar_member_bytes={max_bytes}")
            if data + size > end:
                raise _Unusual  # truncated: the full reader names it
            out.append((member.decode("utf-8", "surrogateescape"), data, size))
        elif kind not in _SKIPPED:
            raise _Unusual  # pax / GNU long-name / sparse / vendor headers
        pos = data + (size + BLOCK - 1) // BLOCK * BLOCK
    if pos < end:
        raise _Unusual  # a partial header at the end: truncated
    return out


def iter_local_samples(path: str | Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {extension: bytes}) per sample of a local shard, as `iter_tar_samples` gives them."""
    path = Path(path)
    max_bytes = limits.current().tar_member_bytes
    try:
        fh = open(path, "rb")  # noqa: SIM115 (closed below, after the last sample)
    except OSError as exc:
        raise DataError(f"{path.name}: unreadable tar ({exc})") from None
    with fh:
        try:
            # the whole header scan comes first: a shard falls back (or fails) before any of its samples is given
            buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            members = _scan(buf, path.name, max_bytes)
        except (_Unusual, ValueError, OSError):  # mmap of an empty file raises ValueError
            yield from iter_tar_samples(path)
            return
        with buf:
            current: str | None = None
            group: dict[str, bytes] = {}
            for member, offset, size in members:
                key, _, ext = member.partition(".")
                if key != current and current is not None:
                    yield current, group
                    group = {}
                current = key
                group[ext] = buf[offset : offset + size]
            if current is not None:
                yield current, group


def shard_samples(url: str) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {extension: bytes}) per sample of one shard: a local path read directly, a URL or `pipe:` through
    webdataset's gopen."""
    if "://" not in url and not url.startswith("pipe:"):
        yield from iter_local_samples(os.path.expanduser(url))
        return
    import webdataset as wds

    stream = wds.gopen(url)
    try:
        yield from iter_tar_samples(stream, name=url)
    finally:
        stream.close()
