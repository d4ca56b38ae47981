"""A LeRobot v3.0 dataset as training episodes, through `reader.LeRobotEpisodes` (random access).

Episodes are permuted per epoch (same permutation on every rank), then split by rank and worker; a worker
decodes only the frames the trainer's stream chose. Torch-free, like every format's `FORMAT.training`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from vlcdata.core.errors import UserError


class LeRobotTrainingEpisodes:
    """The episodes of one LeRobot directory; `units` is None: episodes are read at random, any number of
    processes and workers share them."""

    units = None
    stored_features = False  # items fetch frames

    def __init__(self, root: str, *, train: bool, seed: int, camera: str | None = None, split_nodes: bool = True,
                 splits: tuple[str, ...] | None = None) -> None:
        self.root, self.camera, self.split_nodes, self.splits = root, camera, split_nodes, splits
        self.train, self.seed = train, seed
        self._episodes: Any = None

    def _open(self) -> Any:
        if self._episodes is None:
            try:
                from vlcdata.formats.lerobot.reader import LeRobotEpisodes
            except ImportError as exc:
                raise UserError(f"the LeRobot reader is not available ({exc})") from None
            self._episodes = LeRobotEpisodes(self.root, camera=self.camera)
        return self._episodes

    def check_world(self, world: int) -> None:
        """Any number of processes share the episodes."""

    def __getstate__(self) -> dict[str, Any]:  # workers reopen the dataset themselves
        return {**self.__dict__, "_episodes": None}

    def items(self, epoch: int, rank: int, world: int, worker: int, num_workers: int,
              reject: Callable[[str], None]) -> Iterator[tuple[dict[str, Any], int, Any]]:
        eps = self._open()
        order = np.arange(len(eps))
        if self.train:
            np.random.default_rng([self.seed, epoch]).shuffle(order)
        if self.split_nodes:
            order = order[rank::world]
        order = order[worker::num_workers]
        for i in order:
            meta = eps.meta(int(i))
            if self.splits and meta.get("split") not in self.splits:
                continue
            n = int(meta.get("num_frames") or len(meta.get("frame_steps") or []))

            def fetch(positions: np.ndarray, size: int, i: int = int(i)) -> np.ndarray:
                return np.asarray(eps.frames(i, [int(p) for p in positions]))

            yield meta, n, fetch


def training(source: str, *, train: bool, seed: int, split_nodes: bool = True, shuffle_buffer: int = 256,
             camera: str | None = None, option: str | None = None) -> LeRobotTrainingEpisodes:
    """`FORMAT.training`: the episodes of a LeRobot directory (random access: no shuffle buffer)."""
    return LeRobotTrainingEpisodes(source, train=train, seed=seed, camera=camera, split_nodes=split_nodes)
