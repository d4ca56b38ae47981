"""Encode every stored frame of every episode once with a critic's (or a CLIP's) image tower: feature shards.

One unit per source shard (`vlcmodel.data.features` names the layout). A unit's files are written atomically, then
its completion record (files, sizes, sha256); a rerun skips units whose record and files are intact, so an
interrupted run resumes. Ranks (`--rank/--world-size`, or torchrun's RANK/WORLD_SIZE) take every world-th unit;
whichever finds every unit complete writes the manifest. The image tower is saved beside the features
(`encoder/`), so that training on them keeps a critic that still scores pixels.

Shards are read as the trainer reads them (`vlcdata.formats.webdataset`: `expand_shards`, `tarscan.shard_samples`,
`decode_jpeg_for`), and a record's file names are checked to stay inside OUT (`vlcdata.core.fsutil.checked_path`).
The run is not a `vlcdata.pipeline` job: its units encode raw samples with a critic (no `Episode` passes through
a sink), and its state (`.vlcembed/`: run.json is the bare fingerprint, a record lists the unit's files) is the
layout existing feature directories carry, which a rerun must go on resuming.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import save
from tqdm import tqdm

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import UnsafePath, atomic_write_bytes, atomic_write_json, checked_path, sha256_file
from vlcdata.core.owned import claim_dir
from vlcdata.formats.webdataset.reader import frame_extensions
from vlcdata.formats.webdataset.tarscan import shard_samples
from vlcdata.formats.webdataset.training import decode_jpeg_for, expand_shards
from vlcdata.pipeline.units import WorkUnit
from vlcmodel.data.features import EMBED_STATE_DIR, ENCODER_DIR, FORMAT, MANIFEST, VERSION, unit_files
from vlcmodel.model.preprocess import pixels_from_uint8, resize_crop_uint8
from vlcmodel.model.backbones import ProjectedTower, stored_features

RUN_FILE = "run.json"
FEATURES_MARKER = ".vlcmodel-features.json"


def tower_digest(critic: Any) -> str:
    """sha256 of the image tower's weights: which encoder produced a features directory."""
    h = hashlib.sha256()
    for name, tensor in critic.vision.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().float().numpy().tobytes())
    return h.hexdigest()


def feature_dim(critic: Any) -> int:
    """Width of the stored features: a pretrained tower's own (its projection trains on them), else embed_dim."""
    vision = critic.vision
    return int(vision.projection.in_features) if isinstance(vision, ProjectedTower) else int(critic.config.embed_dim)


def _record_path(out: Path, index: int) -> Path:
    return out / EMBED_STATE_DIR / "done" / f"{index:06d}.json"


def _intact(out: Path, unit: WorkUnit) -> dict[str, Any] | None:
    path = _record_path(out, unit.index)
    if not path.is_file():
        return None
    try:
        record = safejson.load_file(path)
    except DataError:
        return None
    if not isinstance(record, dict) or record.get("uid") != unit.uid or record.get("source") != unit.payload["source"]:
        return None
    for f in record.get("files", []):
        try:  # a name from the record stays inside OUT
            p = checked_path(out, str(f["file"]))
        except UnsafePath:
            return None
        if not p.is_file() or p.stat().st_size != f["bytes"] or sha256_file(p) != f["sha256"]:
            return None
    return record


@torch.no_grad()
def embed_unit(critic: Any, unit: WorkUnit, out: Path, batch_frames: int) -> dict[str, Any]:
    """Encode one source shard; write its features and metadata, then its completion record."""
    size = critic.image_size
    feats: list[np.ndarray] = []
    offsets, metas = [0], []
    for _, members in shard_samples(unit.payload["source"]):
        if "json" not in members:
            continue
        meta = safejson.loads(members["json"], f"{unit.uid}: episode metadata")
        frames = np.stack([decode_jpeg_for(members[e], size) for e in frame_extensions(members)])
        pixels = pixels_from_uint8(torch.from_numpy(np.ascontiguousarray(resize_crop_uint8(frames, size))))
        for i in range(0, len(pixels), batch_frames):
            chunk = pixels[i : i + batch_frames].to(critic.device)[None]
            with critic._autocast():
                stored = stored_features(critic.vision, chunk[0])
            feats.append(stored.float().cpu().numpy().astype(np.float16))
        offsets.append(offsets[-1] + len(frames))
        metas.append(meta)
    dim = feature_dim(critic)
    tensors = {"features": np.concatenate(feats) if feats else np.zeros((0, dim), np.float16),
               "offsets": np.asarray(offsets, dtype=np.int64)}
    tensors_file, meta_file = unit_files(unit.index)
    atomic_write_bytes(out / tensors_file, save(tensors))
    atomic_write_bytes(out / meta_file, json.dumps(metas).encode())
    files = [{"file": f, "bytes": (out / f).stat().st_size, "sha256": sha256_file(out / f)}
             for f in (tensors_file, meta_file)]
    record = {"index": unit.index, "uid": unit.uid, "source": unit.payload["source"], "files": files,
              "episodes": len(metas), "frames": int(offsets[-1])}
    atomic_write_json(_record_path(out, unit.index), record)
    return record


def _prepare(out: Path, fingerprint: dict[str, Any], critic: Any, rank: int) -> None:
    """A new directory gets the fingerprint (and, from rank 0, the encoder); an old one must match it."""
    from vlcmodel.model.checkpoint import save_critic

    claim_dir(out, FEATURES_MARKER, "vlcmodel", "features directory")  # never write into a directory of the user's
    run = out / EMBED_STATE_DIR / RUN_FILE
    if run.is_file():
        previous = safejson.load_file(run)
        if previous != fingerprint:
            changed = sorted(k for k in fingerprint if previous.get(k) != fingerprint.get(k))
            raise UserError(f"--out {out} holds features of another run ({', '.join(changed)} differ): choose a new "
                            "--out")
    elif rank == 0:
        atomic_write_json(run, fingerprint)
    if rank == 0 and not (out / ENCODER_DIR / "config.json").is_file():
        save_critic(critic, out / ENCODER_DIR)


def embed(shards: str, out: str | Path, *, critic_dir: str | None = None, clip: str | None = None, rank: int = 0,
          world_size: int = 1, batch_frames: int = 256, device: str = "cpu", seed: int = 0,
          quiet: bool = False, image_size: int | None = None) -> dict[str, Any] | None:
    """Encode this rank's units; returns the manifest once every unit is complete (else None)."""
    from vlcmodel.model.checkpoint import build_critic, load_critic

    if bool(critic_dir) == bool(clip):
        raise UserError("give exactly one of --critic and --clip")
    if not 0 <= rank < world_size:
        raise UserError(f"--rank {rank} is not in 0..{world_size - 1}")
    urls = expand_shards(shards)
    if not urls:
        raise UserError(f"--shards {shards}: no shard matched")
    if critic_dir and image_size:
        raise UserError("--image-size goes with --clip (a --critic has its own)")
    sizes = {"image_size": image_size} if image_size else {}
    critic = (load_critic(critic_dir, device=device) if critic_dir
              else build_critic(clip, seed=seed, **sizes).to(device))
    critic.eval()
    out = Path(out)
    units = [WorkUnit(i, Path(url).name, {"source": url}) for i, url in enumerate(urls)]
    fingerprint = {"format": FORMAT, "version": VERSION, "sources": urls, "encoder": critic_dir or clip,
                   "tower_sha256": tower_digest(critic), "image_size": critic.image_size}
    _prepare(out, fingerprint, critic, rank)
    mine = [u for u in units[rank::world_size] if _intact(out, u) is None]
    bar = tqdm(total=len(units[rank::world_size]), initial=len(units[rank::world_size]) - len(mine), desc="embed",
               unit="shard", disable=quiet, dynamic_ncols=True)
    for unit in mine:
        record = embed_unit(critic, unit, out, batch_frames)
        bar.update(1)
        bar.set_postfix(episodes=record["episodes"])
    bar.close()
    records = [_intact(out, u) for u in units]
    if any(r is None for r in records) or not (out / ENCODER_DIR / "config.json").is_file():
        return None  # other ranks still have units to do; the last to finish writes the manifest
    manifest = {**fingerprint, "dim": feature_dim(critic), "dtype": "float16",
                "episodes": sum(r["episodes"] for r in records), "frames": sum(r["frames"] for r in records),
                "units": [{k: r[k] for k in ("index", "uid", "source", "files", "episodes", "frames")}
                          for r in records]}
    atomic_write_json(out / MANIFEST, manifest)
    return manifest
