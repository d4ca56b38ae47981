"""A LeRobot dataset's episodes as stored episodes (`.meta`, `.key`, `.num_frames`, `.frames(positions)`), the
shape every format's reader gives the trainer, `vlcdata view` and the format's `sample`."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from vlcdata.formats.lerobot.reader import LeRobotEpisodes


class LeRobotStoredEpisode:
    """One episode with the `StoredEpisode` shape (`.meta`, `.key`, `.num_frames`, `.frames(positions)`)."""

    def __init__(self, episodes: LeRobotEpisodes, i: int) -> None:
        self._episodes, self.index = episodes, i
        self.meta = episodes.meta(i)

    @property
    def key(self) -> str:
        return self.meta["key"]

    @property
    def num_frames(self) -> int:
        return self._episodes.length(self.index)

    def frames(self, positions: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        return self._episodes.frames(self.index, positions)


def iter_stored_lerobot(
    root: Path, limit: int | None = None, camera: str | None = None
) -> Iterator[LeRobotStoredEpisode]:
    """Episodes of a LeRobot dataset; with `limit`, that many spread evenly over the dataset."""
    episodes = LeRobotEpisodes(root, camera=camera)
    n = len(episodes)
    order = range(n) if limit is None or limit >= n else np.unique(np.linspace(0, n - 1, limit).round().astype(int))
    for i in order:
        yield LeRobotStoredEpisode(episodes, int(i))
