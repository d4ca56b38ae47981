"""The critic's training and validation batches, from any registered format: one stream, no file knowledge.

What a dataset holds and in which order its episodes come is the format's (`training_episodes`: the
registry of `vlcdata.formats` for WebDataset shards and LeRobot, `vlcmodel.data.features` for stored frame
features); this module turns their items into batches. Each item keeps its frames encoded until its 12 frame
positions are chosen (shared `vlcdata.core.sampling` policies over the DISTINCT stored frames), and only those
are fetched. Workers only read and decode: each sample carries one set of augmentation parameters for all its
frames, and the trainer augments and normalises the batch on its device (`vlcmodel.data.augment`).

Determinism and resume: the stream is a pure function of (seed, epoch, rank, worker); the random
frames and augmentation of a sample come from a seed derived from (seed, epoch, key). Batches are
composed inside the workers from still-encoded items (`vlcmodel.data.batching`: consecutive items, or groups
of a task's successes and failures) and the DataLoader hands them out round-robin, so "the first N
batches of a rank" is reproducible and a resumed run composes and skips exactly those (decoding nothing).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset

from vlcdata.core import sampling
from vlcdata.core.errors import DataError
from vlcdata.core.sampling import distinct_positions, sample_seed
from vlcdata.formats import get_format
from vlcmodel.data.augment import draw_params
from vlcmodel.data.batching import BatchSettings, Item, make_batches
from vlcmodel.model.preprocess import resize_crop_uint8

KINDS = ("shards", "lerobot", "features")  # the trainer's data options, and the keys of a mixture entry
STORAGE = {"shards": "webdataset", "lerobot": "lerobot"}  # kinds that are storage formats of `vlcdata.formats`


def training_episodes(kind: str, source: Any, *, train: bool, seed: int, **options: Any) -> Any:
    """The episodes of `source` (a shard spec or URL list, a LeRobot directory, a features directory) as the
    format registers them for training: `units` and `items(epoch, rank, world, worker, workers, reject)`.

    options: split_nodes, shuffle_buffer, camera, option (the name given to `source` in errors)."""
    if kind in STORAGE:
        return get_format(STORAGE[kind]).training(source, train=train, seed=seed, **options)
    from vlcmodel.data.features import training  # vlcmodel's own format: its writer needs a critic

    return training(source, train=train, seed=seed, **options)


@dataclass
class StreamSettings:
    """How items become training/validation samples."""

    image_size: int
    num_frames: int = sampling.NUM_FRAMES
    train: bool = True  # random intervals + augmentation; False: linspace, no augmentation
    augment: bool = True
    seed: int = 0
    features: bool = False  # items fetch stored frame features (`vlcmodel.data.features`), not JPEGs


class SampleMaker:
    """(metadata, frame fetcher) -> one sample dict; shared by every dataset's stream and the mixture's."""

    def __init__(self, settings: StreamSettings) -> None:
        self.s = settings
        self._augment = None

    def choose(self, meta: dict[str, Any], num_stored: int, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        if not self.s.train:
            return sampling.eval_positions(meta, num_stored, self.s.num_frames)
        distinct = distinct_positions(meta, num_stored)
        rng = np.random.default_rng(sample_seed(self.s.seed, epoch, str(meta.get("key"))))
        idx, mask = sampling.train_indices(len(distinct), self.s.num_frames, rng)
        return distinct[idx], mask

    def frames(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 [T, S, S, 3]; the trainer augments and normalises them on its device (`vlcmodel.data.augment`)."""
        return torch.from_numpy(np.ascontiguousarray(resize_crop_uint8(frames, self.s.image_size)))

    def augment_params(self, epoch: int, key: str) -> torch.Tensor | None:
        """This video's augmentation (8 numbers, `vlcmodel.data.augment.draw_params`), None without augmentation."""
        if not (self.s.train and self.s.augment):
            return None
        return torch.from_numpy(draw_params(sample_seed(self.s.seed + 1, epoch, key)))

    def make(self, meta: dict[str, Any], num_stored: int, fetch: Any, epoch: int) -> dict[str, Any]:
        positions, mask = self.choose(meta, num_stored, epoch)
        uniq, inverse = np.unique(positions, return_inverse=True)
        frames = fetch(uniq, self.s.image_size)[inverse]  # decode each chosen position once (padding repeats)
        steps = meta.get("frame_steps") or list(range(num_stored))
        caption = meta.get("caption")
        key = str(meta.get("key"))
        features = self.s.features
        return {
            "frames": None if features else self.frames(frames),
            "features": torch.from_numpy(frames.astype(np.float32)) if features else None,  # [T, D]
            "augment": None if features else self.augment_params(epoch, key),
            "mask": torch.from_numpy(mask),
            "caption": caption if caption else None,
            "success": bool(meta.get("success", False)),
            "key": key,
            "task": str(meta.get("task", "")),
            "steps": torch.as_tensor([int(steps[p]) for p in positions], dtype=torch.long),
        }


def _stack(samples: list[dict[str, Any]], name: str) -> torch.Tensor | None:
    values = [s.get(name) for s in samples]
    return None if any(v is None for v in values) else torch.stack(values)


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "frames": _stack(samples, "frames"),  # uint8 [B, T, S, S, 3] (None for stored features)
        "features": _stack(samples, "features"),  # float [B, T, D] of stored features, else None
        "augment": _stack(samples, "augment"),  # [B, 8] augmentation parameters, or None
        "mask": torch.stack([s["mask"] for s in samples]),
        "caption": [s["caption"] for s in samples],
        "success": torch.tensor([s["success"] for s in samples]),
        "key": [s["key"] for s in samples],
        "task": [s["task"] for s in samples],
        "steps": torch.stack([s["steps"] for s in samples]),
    }


def worker_info() -> tuple[int, int]:
    info = torch.utils.data.get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def node_rank() -> tuple[int, int]:
    """(rank, world size): torchrun's RANK / WORLD_SIZE, else an initialised process group, else (0, 1)."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _batches_before(start_batches: int, worker: int, num_workers: int) -> int:
    """How many of a rank's first `start_batches` batches came from `worker` (round-robin hand-out)."""
    return max(0, (start_batches - worker + num_workers - 1) // num_workers)


class BatchStream(IterableDataset):
    """Common part: epochs (infinite when repeat), skip for resume, decode, batch inside the worker."""

    def __init__(self, settings: StreamSettings, batch_size: int, repeat: bool, start_batches: int = 0,
                 batching: BatchSettings | None = None) -> None:
        super().__init__()
        self.settings = settings
        self.batch_size = batch_size
        self.repeat = repeat
        self.start_batches = start_batches
        self.batching = batching  # None: consecutive items (validation); see vlcmodel.data.batching
        self.worker_split = (0, 1)  # (logical worker, workers) of this copy; set by __iter__
        self.rejected: list[str] = []  # bad items met since the last batch handed out (see `reject`)

    def items(self, epoch: int) -> Iterator[tuple[dict[str, Any], int, Any]]:
        """(metadata, stored frame count, fetch(positions, size) -> frames) of this rank's and worker's share."""
        raise NotImplementedError

    def _epochs(self) -> Iterator[Item]:
        """Every item of this worker, epoch after epoch (one epoch without repeat), tagged with its epoch."""
        for epoch in itertools.count() if self.repeat else [0]:
            produced = False
            for meta, num_stored, fetch in self.items(epoch):
                produced = True
                yield meta, num_stored, fetch, epoch
            if not produced:
                return  # this worker holds no data (fewer shards than workers)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        maker = SampleMaker(self.settings)
        worker, num_workers = worker_info()
        # A resumed loader hands its first batch out from worker 0, which must continue where the worker
        # that produced batch `start_batches` stopped: rotate the logical worker ids accordingly.
        worker = (worker + self.start_batches) % num_workers
        self.worker_split = (worker, num_workers)
        skip = _batches_before(self.start_batches, worker, num_workers)
        rank, _ = node_rank()
        self.rejected = []
        batches = make_batches(self._epochs(), self.batch_size, self.batching, [self.settings.seed, rank, worker])
        for items in batches:
            if skip > 0:  # resume: the batch was composed as before, but nothing in it is decoded
                skip -= 1
                self.rejected = []  # counted by the run that trained on this batch
                continue
            samples = []
            for meta, num_stored, fetch, epoch in items:
                try:
                    samples.append(maker.make(meta, num_stored, fetch, epoch))
                except DataError as exc:  # a bad item stays consumed (same batches on resume), only skipped
                    self.reject(str(exc))
            bad, self.rejected = self.rejected, []
            if not samples:
                raise DataError(f"every sample of a batch was bad; the first: {bad[0]}")
            yield {**collate(samples), "bad": bad, "read": len(samples) + len(bad)}

    def reject(self, reason: str) -> None:
        """Skip a bad item (the trainer counts it against --max-bad): it rides along with the next batch."""
        self.rejected.append(reason)


class TrainingStream(BatchStream):
    """Batches of one dataset: the items of its format's training episodes (`training_episodes`)."""

    def __init__(self, episodes: Any, settings: StreamSettings, batch_size: int, *, repeat: bool = True,
                 start_batches: int = 0, batching: BatchSettings | None = None) -> None:
        if episodes.stored_features:  # items fetch stored frame features, not frames
            settings = replace(settings, features=True)
        super().__init__(settings, batch_size, repeat, start_batches, batching)
        self.episodes = episodes

    def items(self, epoch: int) -> Iterator[tuple[dict[str, Any], int, Any]]:
        rank, world = node_rank()
        return self.episodes.items(epoch, rank, world, *self.worker_split, self.reject)


def training_stream(kind: str, source: Any, settings: StreamSettings, batch_size: int, *, repeat: bool = True,
                    split_nodes: bool = True, shuffle_buffer: int = 256, start_batches: int = 0,
                    batching: BatchSettings | None = None, camera: str | None = None,
                    option: str | None = None) -> TrainingStream:
    """The batch stream of one dataset of kind `kind` (see `KINDS`)."""
    episodes = training_episodes(kind, source, train=settings.train, seed=settings.seed, split_nodes=split_nodes,
                                 shuffle_buffer=shuffle_buffer, camera=camera, option=option)
    return TrainingStream(episodes, settings, batch_size, repeat=repeat, start_batches=start_batches,
                          batching=batching)


def make_loader(stream: IterableDataset, workers: int) -> DataLoader:
    """A DataLoader over batches made in the workers; spawn context (fork + decoders can hang)."""
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs = {"multiprocessing_context": "spawn", "persistent_workers": False, "prefetch_factor": 2}
    return DataLoader(stream, batch_size=None, num_workers=workers, pin_memory=torch.cuda.is_available(), **kwargs)
