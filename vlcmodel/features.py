"""Stored frame features: the layout `vlcmodel embed` writes, their reader, and the training stream over them.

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

Units keep the source shards' order and names, so `FeatureStream` visits episodes in exactly the order the pixel
stream (`vlcmodel.data.ShardStream`) does over those shards, and chooses the same 12 positions of each.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file
from torch import Tensor, nn

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import UnsafePath, checked_path, sha256_file
from vlcmodel.backbones import ProjectedTower, pretrained_part, project_stored
from vlcmodel.batching import BatchSettings
from vlcmodel.data import StreamSettings, _BatchStream, node_rank, sample_seed, shuffle_buffer

FORMAT, VERSION = "vlc-features", 1
MANIFEST, ENCODER_DIR, UNITS_DIR, STATE_DIR = "features.json", "encoder", "units", ".vlcembed"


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


class FeatureStream(_BatchStream):
    """Batches of stored features: the pixel stream's episode order, positions and batches, minus the pixels.

    Each batch has "features" (float [B, T, D]) instead of "frames"; `vlcmodel.data.device_inputs` passes
    them to the critic's temporal side (`FeatureCritic`).
    """

    def __init__(self, root: str | Path, settings: StreamSettings, batch_size: int, *, repeat: bool = True,
                 split_nodes: bool = True, shuffle_buffer: int = 256, start_batches: int = 0,
                 batching: BatchSettings | None = None) -> None:
        settings = StreamSettings(**{**settings.__dict__, "features": True})
        super().__init__(settings, batch_size, repeat, start_batches, batching)
        self.root = str(root)
        self.manifest = read_manifest(root)
        self.units = [int(u["index"]) for u in self.manifest["units"]]
        self.split_nodes = split_nodes
        self.shuffle_buffer = shuffle_buffer if settings.train else 0

    def unit_order(self, epoch: int) -> list[int]:
        """The same permutation and split as `ShardStream.shard_urls` over the source shards."""
        units = list(self.units)
        if self.settings.train:
            np.random.default_rng([self.settings.seed, epoch]).shuffle(units)
        if self.split_nodes:
            rank, world = node_rank()
            units = units[rank::world]
        worker, num_workers = self.worker_split
        return units[worker::num_workers]

    def _episodes(self, epoch: int) -> Iterator[tuple[dict[str, Any], np.ndarray]]:
        for index in self.unit_order(epoch):
            feats, offsets, metas = load_unit(self.root, index)
            for i, meta in enumerate(metas):
                yield meta, feats[int(offsets[i]) : int(offsets[i + 1])]

    def items(self, epoch: int) -> Iterator[tuple[dict[str, Any], int, Any]]:
        episodes: Iterator[tuple[dict[str, Any], np.ndarray]] = self._episodes(epoch)
        if self.shuffle_buffer > 1:
            rank, _ = node_rank()
            seed = sample_seed(self.settings.seed, epoch, f"shuffle/{rank}/{self.worker_split[0]}")
            episodes = shuffle_buffer(episodes, self.shuffle_buffer, min(64, self.shuffle_buffer), seed)
        for meta, feats in episodes:

            def fetch(positions: np.ndarray, size: int, feats: np.ndarray = feats) -> np.ndarray:
                return feats[positions]

            yield meta, len(feats), fetch


class FeatureCritic(nn.Module):
    """The critic as the objective sees it when frames come as stored features: its image tower is skipped.

    It holds the full critic (whose frozen tower is saved with it, so checkpoints score pixels as before) and
    hands `encode_frames` the features as they are, or through the new projection of a pretrained tower
    (`backbones.ProjectedTower`: the tower is frozen, its projection trains).
    """

    def __init__(self, critic: nn.Module) -> None:
        super().__init__()
        self.critic = critic
        for p in pretrained_part(critic.vision).parameters():
            p.requires_grad_(False)

    @property
    def logit_scale(self) -> Tensor:
        return self.critic.logit_scale

    def encode_frames(self, features: Tensor) -> Tensor:
        vision = self.critic.vision
        width = vision.projection.in_features if isinstance(vision, ProjectedTower) else self.critic.config.embed_dim
        if features.shape[-1] != width:
            raise ValueError(f"features of width {features.shape[-1]}, the critic's tower gives {width}")
        return project_stored(vision, features)

    def encode_text(self, captions: list[str]) -> Tensor:
        return self.critic.encode_text(captions)

    def score_matrix(self, *args: Any, **kwargs: Any) -> Tensor:
        return self.critic.score_matrix(*args, **kwargs)

    def score_features(self, *args: Any, **kwargs: Any) -> Tensor:
        return self.critic.score_features(*args, **kwargs)


def critic_for_features(root: str | Path, text_tower: str | None, seed: int, overrides: dict[str, Any]) -> Any:
    """A new critic for frozen-feature training: the encoder's image tower (frozen), a fresh temporal side and
    text side (`build_critic`, as a pixel run would start them)."""
    from vlcmodel.checkpoint import build_critic, load_critic

    manifest = read_manifest(root)
    verify(root, manifest)
    encoder = load_critic(Path(root) / ENCODER_DIR)
    cfg = encoder.config
    overrides = {**overrides, "embed_dim": cfg.embed_dim, "image_size": cfg.image_size}
    if cfg.vision_kind == "clip" and cfg.pretrained_vision:
        overrides.pop("embed_dim"), overrides.pop("image_size")  # a pretrained CLIP fixes both
    if cfg.vision_kind in ("hf", "timm_vit"):
        overrides.pop("image_size")  # a ViT tower's position embeddings fix it
    critic = build_critic(cfg.clip, text_tower=text_tower, seed=seed, **overrides)
    try:  # a pretrained tower's projection stays as this seed initialised it: it is trained on the features
        pretrained_part(critic.vision).load_state_dict(pretrained_part(encoder.vision).state_dict(), strict=True)
    except RuntimeError as exc:
        raise UserError(f"--features {root}: its encoder's image tower does not fit --clip {cfg.clip} "
                        f"({str(exc).splitlines()[0]})") from None
    critic.config.pretrained_vision = True
    return critic
