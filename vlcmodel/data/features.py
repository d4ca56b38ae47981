"""Stored frame features: the layout `vlcmodel embed` writes, their reader, and their training episodes.

Why: the paper fine-tunes CLIP's image tower with a 1e-3 learning-rate multiplier, so it barely moves; encoding
every stored frame once and training the temporal transformer and the text side on the stored features skips
the image tower (and the JPEG decoding) at every step.

Layout (version 1) of a features directory:

    features.json              the manifest: format, version, encoder, dim, dtype, units (file, sha256, bytes,
                               episodes), written once every unit is complete
    encoder/                   the image tower's critic (`save_critic`): what a feature-trained critic keeps
    units/NNNNNN.safetensors   one unit per source shard: "features" [frames, D] float16, "offsets" [E + 1]
    units/NNNNNN.json          the unit's episode metadata, in shard order (key, task, caption, frame_steps, ...)
    .vlcembed/done/NNNNNN.json a unit's completion record (its files with sizes and sha256): what a rerun trusts

Units keep the source shards' order and names, so `FeatureEpisodes` visits episodes in exactly the order the
shards' (`vlcdata.formats.webdataset.training.ShardEpisodes`) do, and the stream chooses the same 12 positions of
each. This is vlcmodel's own format (its writer, `vlcmodel.data.embed`, needs a critic), registered for training
beside the storage formats (`vlcmodel.data.streams.training_episodes`). Torch-free, like their readers.

A critic trained on these features is `vlcmodel.train.feature_critic`'s.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from collections.abc import Callable

import numpy as np
from safetensors.numpy import load_file

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import UnsafePath, checked_path, sha256_file
from vlcdata.core.sampling import sample_seed, shuffle_buffer

FORMAT, VERSION = "vlc-features", 1
MANIFEST, ENCODER_DIR, UNITS_DIR = "features.json", "encoder", "units"
EMBED_STATE_DIR = ".vlcembed"  # the embed run's state (fingerprint, completion records): not feature files


def unit_files(index: int) -> tuple[str, str]:
    return f"{UNITS_DIR}/{index:06d}.safetensors", f"{UNITS_DIR}/{index:06d}.json"


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The manifest of a complete features directory (UserError when it is missing or of another format)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise UserError(f"--features {root}: no {MANIFEST} (run `vlcmodel embed` to the end first)")
    doc = safejson.load_file(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise UserError(f"--features {root}: {MANIFEST} is not a {FORMAT} manifest")
    if doc.get("version") != VERSION:
        raise UserError(f"--features {root}: layout version {doc.get('version')}, this vlcmodel reads {VERSION}")
    return doc


def verify(root: str | Path, manifest: dict[str, Any]) -> None:
    """Every unit file is there with the size and sha256 the manifest names (DataError otherwise)."""
    for unit in manifest["units"]:
        for f in unit["files"]:
            try:  # a name from the manifest stays inside the directory
                p = checked_path(Path(root), str(f["file"]))
            except UnsafePath as exc:
                raise DataError(f"{root}: {MANIFEST} names a unit file outside it ({exc})") from None
            if not p.is_file() or p.stat().st_size != f["bytes"] or sha256_file(p) != f["sha256"]:
                raise DataError(f"{root}: {f['file']} is missing or differs from the manifest (re-run vlcmodel embed)")


def load_unit(root: str | Path, index: int) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """(features [frames, D] float16, offsets [E + 1], episode metadata) of one unit."""
    tensors_file, meta_file = unit_files(index)
    tensors = load_file(str(Path(root) / tensors_file))
    metas = safejson.load_file(Path(root) / meta_file)
    return tensors["features"], tensors["offsets"], metas


class FeatureEpisodes:
    """The episodes of a features directory: the shards' episode order, positions and batches, minus the pixels.

    Their items fetch stored features [T, D] (`stored_features`); `vlcmodel.data.augment.device_inputs` passes
    them to the critic's temporal side (`vlcmodel.train.feature_critic.FeatureCritic`).
    """

    stored_features = True

    def __init__(self, root: str | Path, *, train: bool, seed: int, split_nodes: bool = True,
                 shuffle_buffer: int = 256) -> None:
        self.root = str(root)
        self.manifest = read_manifest(root)
        self.unit_indices = [int(u["index"]) for u in self.manifest["units"]]
        self.train, self.seed, self.split_nodes = train, seed, split_nodes
        self.shuffle_buffer = shuffle_buffer if train else 0

    @property
    def units(self) -> int:
        return len(self.unit_indices)

    def check_world(self, world: int) -> None:
        """UserError when there are fewer units than processes."""
        if self.units < world:
            raise UserError(f"{self.units} feature units for {world} processes: every process needs one")

    def unit_order(self, epoch: int, rank: int, world: int, worker: int, num_workers: int) -> list[int]:
        """The same permutation and split as `ShardEpisodes.shard_urls` over the source shards."""
        units = list(self.unit_indices)
        if self.train:
            np.random.default_rng([self.seed, epoch]).shuffle(units)
        if self.split_nodes:
            units = units[rank::world]
        return units[worker::num_workers]

    def _episodes(self, order: list[int]) -> Iterator[tuple[dict[str, Any], np.ndarray]]:
        for index in order:
            feats, offsets, metas = load_unit(self.root, index)
            for i, meta in enumerate(metas):
                yield meta, feats[int(offsets[i]) : int(offsets[i + 1])]

    def items(self, epoch: int, rank: int, world: int, worker: int, num_workers: int,
              reject: Callable[[str], None]) -> Iterator[tuple[dict[str, Any], int, Any]]:
        episodes: Iterator[tuple[dict[str, Any], np.ndarray]] = self._episodes(
            self.unit_order(epoch, rank, world, worker, num_workers))
        if self.shuffle_buffer > 1:
            seed = sample_seed(self.seed, epoch, f"shuffle/{rank}/{worker}")
            episodes = shuffle_buffer(episodes, self.shuffle_buffer, min(64, self.shuffle_buffer), seed)
        for meta, feats in episodes:

            def fetch(positions: np.ndarray, size: int, feats: np.ndarray = feats) -> np.ndarray:
                return feats[positions]

            yield meta, len(feats), fetch


def training(source: str | Path, *, train: bool, seed: int, split_nodes: bool = True, shuffle_buffer: int = 256,
             camera: str | None = None, option: str | None = None) -> FeatureEpisodes:
    """The training episodes of a features directory (the registry's `training` entry for this format)."""
    return FeatureEpisodes(source, train=train, seed=seed, split_nodes=split_nodes, shuffle_buffer=shuffle_buffer)
