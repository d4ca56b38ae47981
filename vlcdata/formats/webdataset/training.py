"""WebDataset shards as training episodes: the shards of a spec, their order by rank and worker, the frames.

Nothing is loaded into memory as a whole: shards (globs, brace lists, local paths or URLs / `pipe:`, opened
with webdataset's public `gopen`) stream through the project's one tar reader (`tarscan.shard_samples`), split
by node (rank) and by worker here, through a seeded shuffle buffer. Each sample keeps its JPEGs encoded until
the trainer's stream has chosen its frame positions, and only those are decoded (`decode_jpeg_for`: at a
reduced DCT scale where the stored frames are at least twice the training size).

Torch-free: the trainer's generic batch stream (`vlcmodel.data.streams`) asks the format registry for
`FORMAT.training` and iterates `items`; the order is a pure function of (seed, epoch, rank, worker).
"""

from __future__ import annotations

import glob
import io
import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from PIL import Image

from vlcdata.core import limits, safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.sampling import sample_seed, shuffle_buffer
from vlcdata.core.schema import metadata_problems
from vlcdata.formats.webdataset.reader import frame_extensions
from vlcdata.formats.webdataset.tarscan import shard_samples

try:
    import simplejpeg
except ImportError:  # a platform without its wheel: PIL decodes (same pixels, slower)
    simplejpeg = None

Item = tuple[dict[str, Any], int, Callable[[np.ndarray, int], np.ndarray]]  # (metadata, stored frames, fetch)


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


class ShardEpisodes:
    """The training (or validation) episodes of a list of shards; `units` is how many shards there are: every
    process and every worker needs one of its own."""

    def __init__(self, urls: list[str], *, train: bool, seed: int, split_nodes: bool = True,
                 shuffle_buffer: int = 256, option: str | None = None) -> None:
        if not urls:
            raise UserError(f"{option}: no shard matched" if option else "no shards matched")
        self.urls = list(urls)
        self.train, self.seed, self.split_nodes = train, seed, split_nodes
        self.shuffle_buffer = shuffle_buffer if train else 0

    stored_features = False  # items fetch frames

    @property
    def units(self) -> int:
        return len(self.urls)

    def check_world(self, world: int) -> None:
        """UserError when there are fewer shards than processes."""
        if len(self.urls) < world:
            raise UserError(f"{len(self.urls)} shards for {world} processes: every process needs at least one shard")

    def shard_urls(self, epoch: int, rank: int, world: int, worker: int, num_workers: int) -> list[str]:
        """One copy's shards of an epoch: one order on every rank, then every world-th per rank, every
        num_workers-th of those per worker."""
        urls = list(self.urls)
        if self.train:
            np.random.default_rng([self.seed, epoch]).shuffle(urls)  # same order on every rank
        if self.split_nodes:
            urls = urls[rank::world]
        return urls[worker::num_workers]

    def items(self, epoch: int, rank: int, world: int, worker: int, num_workers: int,
              reject: Callable[[str], None]) -> Iterator[Item]:
        """(metadata, stored frame count, fetch(positions, size) -> frames) of this copy's share; a sample whose
        metadata is bad goes to `reject` (the trainer counts it against --max-bad)."""
        samples: Iterator[tuple[str, str, dict[str, bytes]]] = (
            (url, key, members) for url in self.shard_urls(epoch, rank, world, worker, num_workers)
            for key, members in shard_samples(url))
        if self.shuffle_buffer > 1:
            seed = sample_seed(self.seed, epoch, f"shuffle/{rank}/{worker}")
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
                reject(str(exc))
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


def training(source: str | list[str], *, train: bool, seed: int, split_nodes: bool = True,
             shuffle_buffer: int = 256, camera: str | None = None, option: str | None = None) -> ShardEpisodes:
    """`FORMAT.training`: the episodes of a shard spec (or of a list of shard URLs, taken as they are); `option`
    names the spec in the error when nothing matches. Shards have no cameras (`camera` is the LeRobot's)."""
    urls = source if isinstance(source, list) else expand_shards(source)
    return ShardEpisodes(urls, train=train, seed=seed, split_nodes=split_nodes, shuffle_buffer=shuffle_buffer,
                         option=option)
