"""Read a dataset directory for the report: its summary facts and a bounded sample of its episodes.

Only reads. WebDataset shards are read twice, front to back: once for every episode's metadata (to pick the
sample and to know every task's caption), once for the picked episodes' encoded frames, which the report
then copies as they are stored (no decode, no re-encode). LeRobot datasets, ours (with a manifest) or any
v2.x/v3.0 one, are read through `LeRobotEpisodes`, which decodes only the frames the strip shows.
"""

from __future__ import annotations

import heapq
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlcdata.core import sampling
from vlcdata.core.errors import UserError
from vlcdata.core.splits import key_fraction
from vlcdata.formats.base import StoredEpisode

STRIP_FRAMES = sampling.NUM_FRAMES


@dataclass
class ViewEpisode:
    """A picked episode: its stored form (frames on demand) and the stored positions the strip shows."""

    stored: StoredEpisode
    positions: list[int]

    @property
    def meta(self) -> dict[str, Any]:
        return self.stored.meta

    def strip_jpegs(self) -> list[bytes]:
        """The strip's frames as JPEG bytes: the stored bytes where the format stores JPEGs."""
        encoded = getattr(self.stored, "encoded_frames", None)
        if encoded is not None:
            return [encoded[p] for p in self.positions]
        from vlcdata.formats.webdataset.writer import encode_jpeg

        return [encode_jpeg(f, quality=85) for f in self.stored.frames(self.positions)]


@dataclass
class DatasetView:
    """What the report shows of a dataset: facts for the summary, the sample, and every episode's metadata
    fields that decide a caption (so failures are captioned from successes the sample may not hold)."""

    directory: Path
    storage: str
    manifest: dict[str, Any] | None
    facts: dict[str, Any]
    episodes: list[ViewEpisode]
    caption_metas: list[dict[str, Any]] = field(default_factory=list)
    seen: int = 0  # episodes read (the sample's population)


def strip_positions(meta: dict[str, Any], num_stored: int, n: int = STRIP_FRAMES) -> list[int]:
    """The stored positions of the critic's `n` evaluation frames, as the scorer picks them
    (`sampling.eval_positions`); padding dropped."""
    positions, mask = sampling.eval_positions(meta, num_stored, n)
    return [int(p) for p in positions[mask]]


def allocate(counts: dict[Any, int], limit: int) -> dict[Any, int]:
    """Split `limit` picks over strata as evenly as their sizes allow (water-filling, deterministic)."""
    quota = {k: 0 for k in counts}
    left = min(limit, sum(counts.values()))
    open_ = sorted(k for k in counts if counts[k] > 0)
    while left > 0 and open_:
        share = max(1, left // len(open_))
        for k in list(open_):
            take = min(share, counts[k] - quota[k], left)
            quota[k] += take
            left -= take
            if quota[k] >= counts[k]:
                open_.remove(k)
            if left == 0:
                break
    return quota


def stratum(meta: dict[str, Any]) -> tuple[str, bool]:
    """Sampling is per task and outcome, so a task's failures show beside its successes."""
    return str(meta.get("task") or ""), bool(meta.get("success"))


def pick(metas: Iterator[tuple[Any, dict[str, Any]]], limit: int) -> tuple[list[Any], list[dict[str, Any]], int]:
    """(refs of the picked episodes in read order, every episode's caption fields, episodes seen).

    Within each (task, outcome), the episodes with the smallest key hash (`key_fraction`): a stable sample
    that does not depend on shard order. Holds at most `limit` refs per stratum."""
    heaps: dict[tuple[str, bool], list[tuple[float, int, Any]]] = defaultdict(list)
    counts: dict[tuple[str, bool], int] = defaultdict(int)
    caption_metas = []
    n = 0
    for ref, meta in metas:
        s = stratum(meta)
        counts[s] += 1
        caption_metas.append({k: meta.get(k) for k in ("caption", "success", "task", "group", "source")})
        item = (-key_fraction(str(meta["key"])), n, ref)
        heap = heaps[s]
        if len(heap) < limit:
            heapq.heappush(heap, item)
        elif item > heap[0]:
            heapq.heapreplace(heap, item)
        n += 1
    quota = allocate(dict(counts), limit)
    chosen = []
    for s, heap in heaps.items():
        chosen += sorted(heap, reverse=True)[:quota[s]]  # smallest hashes first
    return [ref for _, _, ref in sorted(chosen, key=lambda c: c[1])], caption_metas, n


def _webdataset(directory: Path, manifest: dict[str, Any], limit: int) -> tuple[list[ViewEpisode], list, int]:
    from vlcdata.formats.webdataset.reader import iter_stored

    files = [Path(directory) / s["file"] for s in manifest["shards"]]

    def metas() -> Iterator[tuple[Any, dict[str, Any]]]:
        for f in files:
            for ep in iter_stored(f):
                yield (f, ep.key), ep.meta

    refs, caption_metas, seen = pick(metas(), limit)
    wanted: dict[Path, set[str]] = defaultdict(set)
    for f, key in refs:
        wanted[f].add(key)
    found: dict[tuple[Path, str], ViewEpisode] = {}
    for f in files:
        if not wanted[f]:
            continue
        for ep in iter_stored(f):
            if ep.key in wanted[f]:
                found[(f, ep.key)] = ViewEpisode(ep, strip_positions(ep.meta, ep.num_frames))
    return [found[r] for r in refs], caption_metas, seen


def _lerobot(directory: Path, limit: int, camera: str | None) -> tuple[list[ViewEpisode], list, int, Any, list]:
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes
    from vlcdata.formats.lerobot.stored import LeRobotStoredEpisode

    eps = LeRobotEpisodes(directory, camera=camera)
    stored = [LeRobotStoredEpisode(eps, i) for i in range(len(eps))]
    refs, caption_metas, seen = pick(((i, s.meta) for i, s in enumerate(stored)), limit)
    picked = [ViewEpisode(stored[i], strip_positions(stored[i].meta, stored[i].num_frames)) for i in refs]
    return picked, caption_metas, seen, eps, [s.meta for s in stored]


def _counts(metas: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, int]]]:
    out: dict[str, dict[str, dict[str, int]]] = {"by_split": {}, "by_task": {}}
    for m in metas:
        for table, k in (("by_split", "split"), ("by_task", "task")):
            c = out[table].setdefault(str(m.get(k) or ""), {"episodes": 0, "successes": 0, "failures": 0,
                                                             "frames": 0})
            c["episodes"] += 1
            c["successes" if m.get("success") else "failures"] += 1
            c["frames"] += int(m.get("num_frames") or 0)
    return out


def _dir_bytes(directory: Path) -> int:
    return sum(p.stat().st_size for p in Path(directory).rglob("*") if p.is_file() and not p.is_symlink())


def read_dataset(directory: Path, limit: int, camera: str | None = None) -> DatasetView:
    """The report's view of DIR: a vlc dataset (manifest.json, either storage) or a foreign LeRobot one."""
    from vlcdata.dataset.manifest import MANIFEST, read_manifest

    directory = Path(directory)
    if not directory.is_dir():
        raise UserError(f"{directory}: no such dataset directory")
    if (directory / MANIFEST).is_file():
        manifest = read_manifest(directory)
        storage = manifest["storage"]
        if storage == "webdataset":
            episodes, caption_metas, seen = _webdataset(directory, manifest, limit)
        elif storage == "lerobot":
            episodes, caption_metas, seen, _, _ = _lerobot(directory, limit, camera)
        else:
            raise UserError(f"{directory}: the report reads webdataset or lerobot storage, not {storage!r}")
        fr = manifest.get("frames", {})
        facts = {
            "name": manifest["config"].get("name") or directory.name, "storage": storage,
            "command": manifest.get("command"), "totals": manifest["totals"], "by_split": manifest["by_split"],
            "by_task": manifest["by_task"], "by_dataset": manifest.get("by_dataset", {}),
            "frames": {k: fr.get(k) for k in ("stored_frames", "height", "width")},
            "bytes": sum(int(s["bytes"]) for s in manifest["shards"]), "files": len(manifest["shards"]),
            "rejected": manifest.get("rejected", []), "sources": manifest.get("sources", {}),
            "license": manifest["config"].get("license"), "versions": manifest.get("versions", {}),
        }
        return DatasetView(directory, storage, manifest, facts, episodes, caption_metas, seen)
    if (directory / "meta" / "info.json").is_file():
        episodes, caption_metas, seen, eps, metas = _lerobot(directory, limit, camera)
        counts = _counts(metas)
        shape = eps.info["features"][eps.camera].get("shape", [None, None])
        totals = {"episodes": len(metas), "successes": sum(bool(m["success"]) for m in metas),
                  "failures": sum(not m["success"] for m in metas),
                  "frames": sum(int(m["num_frames"]) for m in metas)}
        facts = {
            "name": directory.name, "storage": f"lerobot {eps.version} (not written by vlcdata)", "command": None,
            "totals": totals, **counts, "by_dataset": {},
            "frames": {"stored_frames": None, "height": shape[0], "width": shape[1], "fps": eps.fps,
                       "camera": eps.camera},
            "bytes": _dir_bytes(directory), "files": None, "rejected": [], "sources": {},
            "license": eps.info.get("license"), "versions": {},
        }
        return DatasetView(directory, "lerobot", None, facts, episodes, caption_metas, seen)
    raise UserError(f"{directory} is neither a vlc dataset (no manifest.json) nor a LeRobot dataset "
                    "(no meta/info.json)")
