"""Episode: the one record every source yields and every sink takes."""

from __future__ import annotations

import copy
import hashlib
import math
import re
import typing
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from vlcdata.core import limits
from vlcdata.core.errors import DataError

_KEY_BAD = re.compile(r"[^A-Za-z0-9_\-]+")
MAX_KEY = 90  # KEY.f000.jpg must fit the 100 characters of a USTAR member name
SAFE_KEY = re.compile(rf"^[A-Za-z0-9_\-]{{1,{MAX_KEY}}}$")
SAFE_SPLIT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,63}$")  # names files ({split}-NNNNNN.tar): no / . ..


class InvalidEpisode(DataError, ValueError):
    """An episode that breaks the record's rules: the item is rejected (a ValueError for older callers)."""


def make_key(source: str, dataset: str, split: str, episode_id: str | int) -> str:
    """Stable, unique key without dots (WebDataset splits member names at the first dot); a key over
    MAX_KEY characters keeps its start and ends in a hash of the whole."""
    key = _KEY_BAD.sub("-", f"{source}_{dataset}_{split}_{episode_id}")
    if len(key) > MAX_KEY:
        key = f"{key[:MAX_KEY - 17]}-{hashlib.sha1(key.encode()).hexdigest()[:16]}"
    return key


def check_name(value: object, what: str, pattern: re.Pattern[str] = SAFE_SPLIT) -> str:
    """A name from data that will name a file or a tar member; InvalidEpisode unless it matches `pattern`."""
    if not isinstance(value, str) or not pattern.match(value):
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise InvalidEpisode(f"{what} {shown} is not a safe name (allowed: {pattern.pattern})")
    return value


MAX_STEPS = 10_000_000  # steps of one episode (a day of control at 100 Hz)
MAX_FPS = 1000.0  # control or camera rate; 0 means unknown


def check_text(value: Any, what: str, max_bytes: int) -> None:
    """InvalidEpisode unless `value` is text that can be written: a str of valid Unicode (no lone surrogate,
    which no encoder accepts later) of at most `max_bytes` UTF-8 bytes (limit caption_bytes)."""
    if not isinstance(value, str):
        raise InvalidEpisode(f"{what} is {type(value).__name__}, not text")
    if len(value) > max_bytes:
        raise InvalidEpisode(f"{what} of {len(value)} characters, over the limit caption_bytes={max_bytes}")
    try:
        n = len(value.encode("utf-8"))
    except UnicodeEncodeError:
        raise InvalidEpisode(f"{what} is not valid Unicode text (a lone surrogate)") from None
    if n > max_bytes:
        raise InvalidEpisode(f"{what} of {n} bytes, over the limit caption_bytes={max_bytes}")


@dataclass
class Episode:
    """One video with its caption and provenance; `frames` holds only the stored frames."""

    key: str
    source: str
    dataset: str
    split: str
    caption: str | None  # None for a failure: used only as a negative
    success: bool
    task: str
    frames: np.ndarray  # uint8 T x H x W x 3, RGB
    frame_steps: list[int]  # original step index of each stored frame
    num_steps: int
    fps: float
    embodiment: str
    camera: str
    group: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    # Optional, one row per stored frame: the action taken at that frame's step (not a move between stored
    # frames), and the robot state observed there. float32 [T, A] / [T, S]; None where the source has none.
    action: np.ndarray | None = field(default=None, metadata={"schema": list[list[float]] | None})
    state: np.ndarray | None = field(default=None, metadata={"schema": list[list[float]] | None})

    def __post_init__(self) -> None:
        self.frame_steps = [int(s) for s in self.frame_steps]
        for name in VECTOR_FIELDS:
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, _vectors(value, name, self.key))
        self.validate()

    def validate(self) -> None:
        check_name(self.key, "key", SAFE_KEY)
        check_name(self.split, f"{self.key}: split")
        f = self.frames
        if not isinstance(f, np.ndarray) or f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] != 3:
            raise InvalidEpisode(f"{self.key}: frames must be uint8 T x H x W x 3, got {getattr(f, 'shape', f)}")
        if len(f) == 0:
            raise InvalidEpisode(f"{self.key}: no frames")
        if len(self.frame_steps) != len(f):
            raise InvalidEpisode(f"{self.key}: {len(self.frame_steps)} frame_steps for {len(f)} frames")
        if self.caption is not None:
            check_text(self.caption, f"{self.key}: caption", limits.current().caption_bytes)
            if not self.caption.strip():
                raise InvalidEpisode(f"{self.key}: empty caption (use None for a failure)")
        for name in ("task", "source", "dataset", "embodiment", "camera"):
            check_text(getattr(self, name), f"{self.key}: {name}", limits.current().caption_bytes)
        if isinstance(self.num_steps, bool) or not isinstance(self.num_steps, (int, np.integer)) \
                or not 1 <= self.num_steps <= MAX_STEPS:
            raise InvalidEpisode(f"{self.key}: num_steps {self.num_steps!r} is not a step count in 1..{MAX_STEPS}")
        if not isinstance(self.fps, (int, float, np.number)) or not math.isfinite(self.fps) \
                or not 0 <= self.fps <= MAX_FPS:
            raise InvalidEpisode(f"{self.key}: fps {self.fps!r} is not a frame rate in 0..{MAX_FPS:g} (0: unknown)")
        for name in VECTOR_FIELDS:
            value = getattr(self, name)
            if value is not None and len(value) != len(f):
                raise InvalidEpisode(f"{self.key}: {len(value)} {name} rows for {len(f)} frames")

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def metadata(self) -> dict[str, Any]:
        """All fields but the frames, JSON-ready (the shard's KEY.json); `metadata_schema` lists them.

        `action` / `state` appear only when set (so sources without them write the same bytes as before),
        as lists of rows in the shortest decimal form that reads back as the same float32."""
        meta = {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self)
                if f.name != "frames" and f.name not in VECTOR_FIELDS}
        for name in VECTOR_FIELDS:
            value = getattr(self, name)
            if value is not None:
                meta[name] = [[float(str(x)) for x in row] for row in value]
        meta["num_frames"] = self.num_frames
        meta["height"], meta["width"] = int(self.frames.shape[1]), int(self.frames.shape[2])
        return meta

    def summary(self) -> dict[str, Any]:
        """The few fields the manifest aggregates (kept in completion records)."""
        return {
            "key": self.key,
            "split": self.split,
            "dataset": self.dataset,
            "task": self.task,
            "success": self.success,
            "captioned": self.caption is not None,
            "num_frames": self.num_frames,
            "num_steps": self.num_steps,
            "group": self.group,
        }


FRAME_SHAPE_FIELDS: dict[str, type] = {"num_frames": int, "height": int, "width": int}  # added by `metadata()`
VECTOR_FIELDS = ("action", "state")  # optional per-stored-frame vectors: absent from `metadata()` when None


def _vectors(value: Any, name: str, key: str) -> np.ndarray:
    """float32 [T, D] rows (a [T] array is one value per row); finite values only."""
    arr = np.asarray(value, dtype=np.float32)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{key}: {name} must be T x D, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{key}: {name} has NaN or infinite values")
    return arr


def metadata_schema() -> list[tuple[str, Any]]:
    """(name, type) of every field of `Episode.metadata()`, in its order (the frames are stored apart).

    Derived from the dataclass, so a new Episode field reaches the dataset card (and any schema check)
    without a second list to keep in step."""
    hints = typing.get_type_hints(Episode)
    return [(f.name, f.metadata.get("schema", hints[f.name])) for f in fields(Episode) if f.name != "frames"] \
        + list(FRAME_SHAPE_FIELDS.items())
