"""Streaming training/validation batches from WebDataset shards or a LeRobot v3.0 dataset.

Nothing is loaded into memory as a whole: shards (globs, brace lists, local paths or URLs / `pipe:`,
opened with webdataset's public `gopen`) stream through the project's one tar reader
(`vlcdata.formats.webdataset.reader`), split by node (rank) and by DataLoader worker here, through a
seeded shuffle buffer. Each sample keeps its JPEGs encoded until its 12 frame positions are chosen (shared
`vlcdata.core.sampling` policies over the DISTINCT stored frames), and only those are decoded (at a reduced
DCT scale where the stored frames are at least twice the training size). Workers only read and decode: each
sample carries one set of augmentation parameters for all its frames, and the trainer augments and normalises
the batch on its device (`device_inputs`, `vlcmodel.augment`).

Determinism and resume: the stream is a pure function of (seed, epoch, rank, worker); the random
frames and augmentation of a sample come from a seed derived from (seed, epoch, key). Batches are
composed inside the workers from still-encoded items (`vlcmodel.batching`: consecutive items, or groups
of a task's successes and failures) and the DataLoader hands them out round-robin, so "the first N
batches of a rank" is reproducible and a resumed run composes and skips exactly those (decoding nothing).
"""

from __future__ import annotations

import glob
import hashlib
import io
import itertools
import os
import random
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, IterableDataset

from vlcdata.core import limits, safejson, sampling
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.schema import metadata_problems
from vlcdata.formats.webdataset.reader import frame_extensions, iter_tar_samples
from vlcmodel.augment import augment_pixels, draw_params
from vlcmodel.batching import BatchSettings, Item, make_batches
from vlcmodel.preprocess import resize_crop_uint8
from vlcmodel.tarscan import iter_local_samples

try:
    import simplejpeg
except ImportError:  # a platform without its wheel: PIL decodes (same pixels, slower)
    simplejpeg = None

T = TypeVar("T")


def expand_shards(spec: str | list[str]) -> list[str]:
    """Shard URLs from globs, brace lists (`train-{000000..000009}.tar`), URLs; several joined by '::' or a list."""
    import webdataset as wds

    parts = spec if isinstance(spec, list) else [p for p in str(spec).split("::") if p]
    urls: list[str] = []
    for part in parts:
        for url in wds.shardlists.expand_urls(part):
            if "://" not in url and not url.startswith("pipe:") and any(ch in url for ch in "*?["):
                urls.extend(sorted(glob.glob(os.path.expanduser(url))))
            else:
                urls.append(url)
    return urls


def distinct_positions(meta: dict[str, Any], num_stored: int) -> np.ndarray:
    """Stored positions that hold distinct original steps (short episodes store repeated steps)."""
    steps = meta.get("frame_steps")
    if not steps or len(steps) != num_stored:
        return np.arange(num_stored, dtype=np.int64)
    _, first = np.unique(np.asarray(steps, dtype=np.int64), return_index=True)
    return np.sort(first).astype(np.int64)


def sample_seed(seed: int, epoch: int, key: str) -> int:
    digest = hashlib.blake2b(f"{seed}/{epoch}/{key}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


def _draft_request(width: int, height: int, size: int) -> tuple[int, int] | None:
    """The smallest (w, h) a frame may decode at for training size `size` (short side `size`, same aspect), or
    None when its short side is under twice `size` (no reduced scale then)."""
    short = min(width, height)
    if short < 2 * size:
        return None
    return max(size, size * width // short), max(size, size * height // short)


def _draft_factor(width: int, height: int, size: int) -> int:
    """The DCT scale divisor (1, 2, 4 or 8) for `_draft_request`, chosen as PIL's `draft` chooses it."""
    request = _draft_request(width, height, size)
    if request is None:
        return 1
    room = min(width // request[0], height // request[1])
    return next(f for f in (8, 4, 2, 1) if room >= f)


def decode_jpeg_for(data: bytes, size: int) -> np.ndarray:
    """One JPEG as uint8 [H, W, 3], decoded at a reduced DCT scale (1/2, 1/4, 1/8) where the stored frame's
    short side is at least twice the training size `size` (several times less work, and never smaller than
    `size`, so the resize to `size` that follows loses nothing it would have kept).

    Through simplejpeg (libjpeg-turbo straight into a numpy array: a third less time per frame than PIL here,
    the same pixels) where it is installed, else PIL; both decode with the same DCT and upsampling."""
    if simplejpeg is not None:
        try:
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError as exc:
            raise DataError(f"undecodable JPEG ({exc})") from None
        limits.check_image(width, height, "JPEG")
        f = _draft_factor(width, height, size)
        try:
            return simplejpeg.decode_jpeg(data, "RGB", min_height=-(-height // f), min_width=-(-width // f))
        except ValueError as exc:  # corrupt or truncated data (strict: warnings are errors too)
            raise DataError(f"undecodable JPEG ({exc})") from None
    try:
        with Image.open(io.BytesIO(data), formats=("JPEG",)) as im:
            limits.check_image(*im.size, "JPEG")
            request = _draft_request(*im.size, size)
            if request is not None:
                im.draft("RGB", request)
            im.load()
            return np.asarray(im.convert("RGB") if im.mode != "RGB" else im)
    except DataError:
        raise
    except Exception as exc:  # PIL raises many types for bad data
        raise DataError(f"undecodable JPEG ({exc})") from None


def device_inputs(batch: dict[str, Any], device: torch.device, out: torch.Tensor | None = None) -> torch.Tensor:
    """What the critic's frame side eats, on `device`: stored features as they are (`vlcmodel.features`), or
    the uint8 frames augmented (when the batch carries parameters) and normalised there (`vlcmodel.augment`)."""
    if batch.get("features") is not None:
        return batch["features"].to(device, non_blocking=True)
    frames = batch["frames"].to(device, non_blocking=True)
    params = batch.get("augment")
    return augment_pixels(frames, None if params is None else params.to(device), out=out)


class DeviceInputs:
    """`device_inputs` for a training loop: on a CPU it writes every batch into one reused pixel buffer.

    Why: a batch of float pixels at 224 px is ~60 MB per 8 videos, above glibc's mmap threshold, so a fresh
    tensor per batch is fresh pages from the kernel, zero-filled and faulted in: measured here, that cost more
    than the augmentation itself. The previous batch's pixels are overwritten: a loop takes the next batch only
    after its step is done (the backward pass has used them). CUDA's caching allocator already reuses memory.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._buffer: torch.Tensor | None = None

    def __call__(self, batch: dict[str, Any]) -> torch.Tensor:
        if self.device.type != "cpu":
            return device_inputs(batch, self.device)
        inputs = device_inputs(batch, self.device, self._buffer)
        if batch.get("features") is None:
            self._buffer = inputs
        return inputs


@dataclass
class StreamSettings:
    """How items become training/validation samples."""

    image_size: int
    num_frames: int = sampling.NUM_FRAMES
    train: bool = True  # random intervals + augmentation; False: linspace, no augmentation
    augment: bool = True
    seed: int = 0
    features: bool = False  # items fetch stored frame features (`vlcmodel.features`), not JPEGs


class SampleMaker:
    """(metadata, frame fetcher) -> one sample dict; shared by the WebDataset and LeRobot streams."""

    def __init__(self, settings: StreamSettings) -> None:
        self.s = settings
        self._augment = None

    def choose(self, meta: dict[str, Any], num_stored: int, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        distinct = distinct_positions(meta, num_stored)
        if self.s.train:
            rng = np.random.default_rng(sample_seed(self.s.seed, epoch, str(meta.get("key"))))
            idx, mask = sampling.train_indices(len(distinct), self.s.num_frames, rng)
        else:
            idx, mask = sampling.eval_indices(len(distinct), self.s.num_frames)
        return distinct[idx], mask

    def frames(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 [T, S, S, 3]; the trainer augments and normalises them on its device (`vlcmodel.augment`)."""
        return torch.from_numpy(np.ascontiguousarray(resize_crop_uint8(frames, self.s.image_size)))

    def augment_params(self, epoch: int, key: str) -> torch.Tensor | None:
        """This video's augmentation (8 numbers, `vlcmodel.augment.draw_params`), None without augmentation."""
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


def _worker() -> tuple[int, int]:
    info = torch.utils.data.get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def node_rank() -> tuple[int, int]:
    """(rank, world size): torchrun's RANK / WORLD_SIZE, else an initialised process group, else (0, 1)."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def shuffle_buffer(items: Iterable[T], size: int, initial: int, seed: int) -> Iterator[T]:
    """Items in a seeded random order, holding at most `size` of them.

    The buffer starts giving items out once it holds `initial` (at most `size`); until it is full, two
    items are read for each one given out; each one given out is a seeded random pick (random.Random).
    These are the semantics of webdataset's `shuffle` stage, so a run's sample order is the one it was.
    """
    rng = random.Random(seed)
    initial = min(initial, size)
    buf: list[T] = []

    def pick() -> T:
        k = rng.randint(0, len(buf) - 1)
        buf[k], buf[-1] = buf[-1], buf[k]
        return buf.pop()

    stream = iter(items)
    for item in stream:
        buf.append(item)
        if len(buf) < size:
            buf.extend(itertools.islice(stream, 1))
        if len(buf) >= initial:
            yield pick()
    while buf:
        yield pick()


def _batches_before(start_batches: int, worker: int, num_workers: int) -> int:
    """How many of a rank's first `start_batches` batches came from `worker` (round-robin hand-out)."""
    return max(0, (start_batches - worker + num_workers - 1) // num_workers)


class _BatchStream(IterableDataset):
    """Common part: epochs (infinite when repeat), skip for resume, decode, batch inside the worker."""

    def __init__(self, settings: StreamSettings, batch_size: int, repeat: bool, start_batches: int = 0,
                 batching: BatchSettings | None = None) -> None:
        super().__init__()
        self.settings = settings
        self.batch_size = batch_size
        self.repeat = repeat
        self.start_batches = start_batches
        self.batching = batching  # None: consecutive items (validation); see vlcmodel.batching
        self.worker_split = (0, 1)  # (logical worker, workers) of this copy; set by __iter__
        self.rejected: list[str] = []  # bad items met since the last batch handed out (see `reject`)

    def items(self, epoch: int) -> Iterator[tuple[dict[str, Any], int, Any]]:
        """(metadata, stored frame count, fetch(positions) -> frames) of this rank's and worker's share."""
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
        worker, num_workers = _worker()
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


class ShardStream(_BatchStream):
    """Batches from WebDataset shards (see the module docstring)."""

    def __init__(self, urls: list[str], settings: StreamSettings, batch_size: int, *, repeat: bool = True,
                 split_nodes: bool = True, shuffle_buffer: int = 256, start_batches: int = 0,
                 batching: BatchSettings | None = None) -> None:
        super().__init__(settings, batch_size, repeat, start_batches, batching)
        if not urls:
            raise UserError("no shards matched")
        self.urls = list(urls)
        self.split_nodes = split_nodes
        self.shuffle_buffer = shuffle_buffer if settings.train else 0

    def shard_urls(self, epoch: int) -> list[str]:
        """This copy's shards of an epoch: one order on every rank, then every world-th per rank, every
        num_workers-th of those per worker."""
        urls = list(self.urls)
        if self.settings.train:
            np.random.default_rng([self.settings.seed, epoch]).shuffle(urls)  # same order on every rank
        if self.split_nodes:
            rank, world = node_rank()
            urls = urls[rank::world]
        worker, num_workers = self.worker_split
        return urls[worker::num_workers]

    def items(self, epoch: int) -> Iterator[tuple[dict[str, Any], int, Any]]:
        samples: Iterator[tuple[str, str, dict[str, bytes]]] = (
            (url, key, members) for url in self.shard_urls(epoch) for key, members in _tar_samples(url))
        if self.shuffle_buffer > 1:
            rank, _ = node_rank()
            seed = sample_seed(self.settings.seed, epoch, f"shuffle/{rank}/{self.worker_split[0]}")
            samples = shuffle_buffer(samples, self.shuffle_buffer, min(64, self.shuffle_buffer), seed)
        for url, key, sample in samples:
            if "json" not in sample:
                continue
            where = f"{url} {key}"
            try:  # KEY.json is untrusted input: bounded parse, then the Episode schema
                meta = safejson.loads(sample["json"], f"{where}.json")
                problems = metadata_problems(meta)
                if problems:
                    raise DataError(f"{where}.json: {problems[0]}")
            except DataError as exc:
                self.reject(str(exc))
                continue
            exts = frame_extensions(sample)

            def fetch(positions: np.ndarray, size: int, sample: dict[str, bytes] = sample, exts: list[str] = exts,
                      where: str = where) -> np.ndarray:
                try:
                    frames = [decode_jpeg_for(sample[exts[int(p)]], size) for p in positions]
                except DataError as exc:
                    raise DataError(f"{where}: {exc}") from None
                shapes = sorted({str(f.shape) for f in frames})
                if len(shapes) > 1:
                    raise DataError(f"{where}: frames of mixed sizes ({', '.join(shapes)})")
                return np.stack(frames)

            yield meta, len(exts), fetch


class LeRobotStream(_BatchStream):
    """Batches from a LeRobot v3.0 dataset via `vlcdata.formats.lerobot.reader.LeRobotEpisodes` (random access).

    Episodes are permuted per epoch (same permutation on every rank), then split by rank and worker.
    """

    def __init__(self, root: str, settings: StreamSettings, batch_size: int, *, camera: str | None = None,
                 repeat: bool = True, split_nodes: bool = True, splits: tuple[str, ...] | None = None,
                 start_batches: int = 0, batching: BatchSettings | None = None) -> None:
        super().__init__(settings, batch_size, repeat, start_batches, batching)
        self.root, self.camera, self.split_nodes, self.splits = root, camera, split_nodes, splits
        self._episodes: Any = None

    def _open(self) -> Any:
        if self._episodes is None:
            try:
                from vlcdata.formats.lerobot.reader import LeRobotEpisodes
            except ImportError as exc:
                raise UserError(f"the LeRobot reader is not available ({exc})") from None
            self._episodes = LeRobotEpisodes(self.root, camera=self.camera)
        return self._episodes

    def __getstate__(self) -> dict[str, Any]:  # workers reopen the dataset themselves
        return {**self.__dict__, "_episodes": None}

    def items(self, epoch: int) -> Iterator[tuple[dict[str, Any], int, Any]]:
        eps = self._open()
        order = np.arange(len(eps))
        if self.settings.train:
            np.random.default_rng([self.settings.seed, epoch]).shuffle(order)
        (rank, world), (worker, num_workers) = node_rank(), self.worker_split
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


def _tar_samples(url: str) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The samples of one shard: a local path read directly, a URL or `pipe:` through webdataset's gopen."""
    if "://" not in url and not url.startswith("pipe:"):
        yield from iter_local_samples(os.path.expanduser(url))
        return
    import webdataset as wds

    stream = wds.gopen(url)
    try:
        yield from iter_tar_samples(stream, name=url)
    finally:
        stream.close()


def make_loader(stream: IterableDataset, workers: int) -> DataLoader:
    """A DataLoader over batches made in the workers; spawn context (fork + decoders can hang)."""
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs = {"multiprocessing_context": "spawn", "persistent_workers": False, "prefetch_factor": 2}
    return DataLoader(stream, batch_size=None, num_workers=workers, pin_memory=torch.cuda.is_available(), **kwargs)
