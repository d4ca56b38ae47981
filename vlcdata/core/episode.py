"""Episode: the one record every source yields and every sink takes."""

from __future__ import annotations

import re
import typing
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

_KEY_BAD = re.compile(r"[^A-Za-z0-9_\-]+")


def make_key(source: str, dataset: str, split: str, episode_id: str | int) -> str:
    """Stable, unique key without dots (WebDataset splits member names at the first dot)."""
    raw = f"{source}_{dataset}_{split}_{episode_id}"
    return _KEY_BAD.sub("-", raw)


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

    def __post_init__(self) -> None:
        self.frame_steps = [int(s) for s in self.frame_steps]
        self.validate()

    def validate(self) -> None:
        f = self.frames
        if not isinstance(f, np.ndarray) or f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] != 3:
            raise ValueError(f"{self.key}: frames must be uint8 T x H x W x 3, got {getattr(f, 'shape', f)}")
        if len(f) == 0:
            raise ValueError(f"{self.key}: no frames")
        if len(self.frame_steps) != len(f):
            raise ValueError(f"{self.key}: {len(self.frame_steps)} frame_steps for {len(f)} frames")
        if "." in self.key:
            raise ValueError(f"{self.key}: keys must not contain dots")
        if self.caption is not None and not self.caption.strip():
            raise ValueError(f"{self.key}: empty caption (use None for a failure)")

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def metadata(self) -> dict[str, Any]:
        """All fields but the frames, JSON-ready (the shard's KEY.json); `metadata_schema` lists them."""
        meta = {k: v for k, v in asdict(self).items() if k != "frames"}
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


def metadata_schema() -> list[tuple[str, Any]]:
    """(name, type) of every field of `Episode.metadata()`, in its order (the frames are stored apart).

    Derived from the dataclass, so a new Episode field reaches the dataset card (and any schema check)
    without a second list to keep in step."""
    hints = typing.get_type_hints(Episode)
    return [(f.name, hints[f.name]) for f in fields(Episode) if f.name != "frames"] + list(FRAME_SHAPE_FIELDS.items())
