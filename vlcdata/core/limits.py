"""Bounds on untrusted input: how much one item of a dataset may cost before it is rejected.

Every check that reads data someone else made (a pickle, a tar member, a JPEG, a JSON document, one item's
time) asks `current()` for its bound and raises `DataError` past it, so the item is rejected with a reason
and the run goes on. The defaults are far above anything a real dataset needs and far below what exhausts
a worker. A run installs its limits with `use()` in every process that reads (the job hands them to each
unit); users raise one with `--bound NAME=VALUE` (`parse_limits`). docs/design.md lists them.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from vlcdata.core.errors import DataError, UserError

MiB = 1 << 20


@dataclass(frozen=True)
class Limits:
    pickle_bytes: int = 64 * MiB  # one low_dim_obs.pkl file (real ones are a few MB)
    pickle_array_bytes: int = 256 * MiB  # one array or bytearray a pickle asks to allocate
    pickle_nodes: int = 1_000_000  # objects in an unpickled tree, a shared object counted each time it is reached
    pickle_depth: int = 100  # nesting of lists/dicts/objects in a pickle
    item_seconds: float = 600.0  # reading (or simulating) one item; 0 turns the limit off
    tar_member_bytes: int = 64 * MiB  # one member of a WebDataset tar (a 224 px JPEG is ~20 kB)
    image_pixels: int = 4096 * 4096  # one decoded JPEG/PNG frame (width x height)
    json_bytes: int = 256 * MiB  # one JSON document (KEY.json, manifest, run.json, done record)
    json_depth: int = 64  # nesting of a JSON document
    json_number_digits: int = 100  # characters of one JSON number
    frames_per_sample: int = 4096  # frame members of one stored sample (48 as written here)
    caption_bytes: int = 64 << 10  # one caption (or task / camera name), UTF-8; real ones are under 1 kB
    parquet_rows: int = 10_000_000  # rows of one parquet file (data or meta/episodes), from its footer
    episodes_listed: int = 1_000_000  # episodes (or shards) one dataset's metadata may list
    shards_listed: int = 100_000  # shards (TFRecord files) one dataset's metadata may list
    worker_memory: int = 32 << 30  # address space (RLIMIT_AS) of one pool worker; 0 turns the cap off
    unit_seconds: float = 3600.0  # a pool with no unit finished this long is hung (C code that never returns)
    record_bytes: int = 1 << 30  # one TFRecord record (one Open X episode; real ones are a few MB to ~100 MB)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


DEFAULT = Limits()
_current = DEFAULT


def current() -> Limits:
    """The limits in force in this process."""
    return _current


@contextmanager
def use(limits: Limits | None) -> Iterator[Limits]:
    """Install `limits` (None: keep the current ones) for the block; workers call this per unit."""
    global _current
    previous = _current
    _current = limits or previous
    try:
        yield _current
    finally:
        _current = previous


def check_image(width: int, height: int, what: str = "image") -> None:
    """DataError for a picture over `image_pixels`, from its header, before it is decoded."""
    cap = current().image_pixels
    if width * height > cap:
        raise DataError(f"{what} of {width}x{height} pixels, over the limit image_pixels={cap}")


def parse_limits(values: list[str] | None) -> Limits:
    """`--bound NAME=VALUE` options (VALUE may be 2e9, 64M, 1G) -> Limits; UserError names the choices."""
    kinds = {f.name: f.type for f in fields(Limits)}
    changes: dict[str, Any] = {}
    for text in values or []:
        name, sep, raw = text.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in kinds:
            raise UserError(f"--bound {text!r}: expected NAME=VALUE with NAME one of {', '.join(kinds)}")
        try:
            value = _number(raw.strip())
        except ValueError:
            raise UserError(f"--bound {text!r}: {raw.strip()!r} is not a number") from None
        if not math.isfinite(value) or value < 0 or value > 2**62:
            raise UserError(f"--bound {text!r}: must be a finite number >= 0")
        changes[name] = float(value) if kinds[name] in (float, "float") else int(value)
    return replace(DEFAULT, **changes)


def _number(raw: str) -> float:
    units = {"k": 1 << 10, "m": MiB, "g": 1 << 30}
    if raw[-1:].lower() in units:
        return float(raw[:-1]) * units[raw[-1].lower()]
    return float(raw)
