"""`merge` and `split`: new WebDataset datasets from stored ones, through the normal dataset job (resume, lock,
manifest, card), with every frame copied as its stored JPEG bytes: nothing is decoded or re-encoded.

Each input shard is one work unit; a unit copies its shard's episodes into `{split}-{unit:06d}.tar`. Merge
keeps every episode's split; split moves a hash-chosen fraction of the train episodes to val (`hash_split`,
the rule ingest uses, so a key lands in the same split whichever way it got there); keys never change.
"""

from __future__ import annotations

import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import sha256_file
from vlcdata.core.splits import hash_split
from vlcdata.dataset.manifest import read_manifest
from vlcdata.pipeline.units import UnitWriter, WorkUnit

FRAME_FIELDS = ("stored_frames", "height", "width")


@dataclass
class CopiedEpisode:
    """A stored episode on its way to a new shard: its KEY.json (split perhaps changed) and its JPEG bytes.
    The WebDataset writer stores `encoded_frames` as they are."""

    meta: dict[str, Any]
    encoded_frames: list[bytes]

    @property
    def key(self) -> str:
        return self.meta["key"]

    @property
    def split(self) -> str:
        return self.meta["split"]

    @property
    def num_frames(self) -> int:
        return len(self.encoded_frames)

    def metadata(self) -> dict[str, Any]:
        return self.meta

    def summary(self) -> dict[str, Any]:
        m = self.meta
        return {"key": m["key"], "split": m["split"], "dataset": m["dataset"], "task": m["task"],
                "success": bool(m["success"]), "captioned": m.get("caption") is not None,
                "num_frames": int(m["num_frames"]), "num_steps": int(m["num_steps"]), "group": m.get("group")}


@dataclass(frozen=True)
class CopySource:
    """Units: one input shard each (payload: its path and checksum, the new split rule, the input's rejects)."""

    name: str = "copy"

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        from vlcdata.formats.webdataset.reader import iter_stored

        p = unit.payload
        path = Path(p["file"])
        if sha256_file(path) != p["sha256"]:  # the input changed since the plan (or was corrupt): stop, never copy
            raise DataError(f"{path}: sha256 differs from its dataset's manifest")
        for r in p.get("rejected", []):
            writer.reject(str(r.get("item", "")), str(r.get("reason", "")),
                          **({"dataset": r["dataset"]} if r.get("dataset") else {}))
        for ep in iter_stored(path):
            meta = dict(ep.meta)
            meta["split"] = hash_split(meta["key"], p["val_fraction"], meta["split"])
            writer.add(CopiedEpisode(meta, ep.encoded_frames))


def _inputs(directories: list[Path]) -> list[dict[str, Any]]:
    """The input manifests; UserError unless all are WebDataset with the same frame count and size."""
    manifests = []
    for d in directories:
        if not Path(d).is_dir():
            raise UserError(f"{d}: no such dataset directory")
        m = read_manifest(d)
        if m["storage"] != "webdataset":
            raise UserError(f"{d}: storage {m['storage']}; merge and split copy WebDataset shards only "
                            "(ingest the source again with --format webdataset)")
        manifests.append(m)
    first = manifests[0].get("frames", {})
    for d, m in zip(directories[1:], manifests[1:], strict=True):
        fr = m.get("frames", {})
        if fr.get("stored_frames") != first.get("stored_frames"):
            raise UserError(f"{d} stores {fr.get('stored_frames')} frames per episode, {directories[0]} stores "
                            f"{first.get('stored_frames')}: a dataset has one frame count")
        if (fr.get("width"), fr.get("height")) != (first.get("width"), first.get("height")):
            raise UserError(f"{d} has {fr.get('width')}x{fr.get('height')} frames, {directories[0]} has "
                            f"{first.get('width')}x{first.get('height')}: a dataset has one resolution")
    return manifests


def _keys(path: Path) -> list[str]:
    """The episode keys of a shard, from its member headers (no member data is read)."""
    try:
        with tarfile.open(path, "r") as tar:
            return [info.name[:-5] for info in tar if info.name.endswith(".json")]
    except (tarfile.TarError, OSError) as exc:
        raise UserError(f"{path}: unreadable tar ({exc})") from None


def plan_copy(directories: list[Path], val_fraction: float) -> tuple[list[WorkUnit], dict[str, Any]]:
    """(units, what the job needs besides: fingerprint, frame_info, sources). UserError on mismatched inputs
    or an episode key held by two inputs (the merged dataset would hold it twice)."""
    directories = [Path(d) for d in directories]
    manifests = _inputs(directories)
    units: list[WorkUnit] = []
    owner: dict[str, Path] = {}
    sources: dict[str, Any] = {}
    for d, m in zip(directories, manifests, strict=True):
        sources.update(m.get("sources", {}))
        for j, shard in enumerate(m["shards"]):
            path = (d / shard["file"]).resolve()
            if len(directories) > 1:
                for key in _keys(path):
                    if key in owner and owner[key] != d:
                        raise UserError(f"episode {key} is in both {owner[key]} and {d}; a merged dataset holds "
                                        "each key once")
                    owner[key] = d
            units.append(WorkUnit(len(units), f"{d.name}/{shard['file']}", {
                "file": str(path), "sha256": shard["sha256"], "val_fraction": val_fraction,
                "rejected": m.get("rejected", []) if j == 0 else []}))
    fingerprint = {
        "name": " + ".join(str(m["config"].get("name") or d.name) for d, m in zip(directories, manifests,
                                                                                  strict=True)),
        "inputs": [{"dir": str(d.resolve()), "config": m["config"],
                    "shards": [s["sha256"] for s in m["shards"]]} for d, m in zip(directories, manifests, strict=True)],
        "val_fraction": val_fraction,
    }
    frame_info = dict(manifests[0].get("frames", {}))
    return units, {"fingerprint": fingerprint, "frame_info": frame_info, "sources": sources}
