"""manifest.json: what a dataset directory holds, assembled from per-unit completion records.

Completion records live in `OUT/.vlcdata/done/{unit:06d}.json`; each lists the files its unit wrote,
a summary of every episode and the items it rejected. The manifest is a pure function of the records,
so an interrupted run resumed later assembles exactly the manifest of an uninterrupted one.
"""

from __future__ import annotations

import re
import sys
from collections import defaultdict
from importlib import metadata
from pathlib import Path
from typing import Any

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import UnsafePath, checked_path

FORMAT = "vlc-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
_VERSIONED = ("vlc", "numpy", "pillow", "webdataset", "metaworld", "mujoco", "gymnasium", "pyarrow", "av",
              "tensorflow", "tensorflow-datasets", "torch")


def package_versions(extra: tuple[str, ...] = ()) -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in _VERSIONED + extra:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def _counter() -> dict[str, int]:
    return {"episodes": 0, "successes": 0, "failures": 0, "captioned": 0, "frames": 0}


def _count(c: dict[str, int], ep: dict[str, Any]) -> None:
    c["episodes"] += 1
    c["successes" if ep["success"] else "failures"] += 1
    c["captioned"] += int(ep["captioned"])
    c["frames"] += ep["num_frames"]


def build_manifest(
    records: list[dict[str, Any]],
    *,
    storage: str,
    command: str,
    config: dict[str, Any],
    frame_info: dict[str, Any] | None = None,
    sources: dict[str, Any] | None = None,
    limits: dict[str, Any] | None = None,
) -> dict[str, Any]:
    records = sorted(records, key=lambda r: r["index"])
    totals = _counter()
    by: dict[str, dict[str, dict[str, int]]] = {k: defaultdict(_counter) for k in ("split", "task", "dataset")}
    by_split_task: dict[str, dict[str, dict[str, int]]] = defaultdict(lambda: defaultdict(_counter))
    groups: set[str] = set()
    shards, rejected = [], []
    seen_steps = 0
    for rec in records:
        shards.extend(rec["files"])
        rejected.extend(rec["rejected"])
        for r in rec["rejected"]:  # sources that tag rejects with their dataset get per-dataset skip counts
            if r.get("dataset"):
                c = by["dataset"][r["dataset"]]
                c["rejected"] = c.get("rejected", 0) + 1
        for ep in rec["episodes"]:
            _count(totals, ep)
            for k in by:
                _count(by[k][ep[k]], ep)
            _count(by_split_task[ep["split"]][ep["task"]], ep)
            seen_steps += ep["num_steps"]
            if ep.get("group"):
                groups.add(ep["group"])
    totals["source_steps"] = seen_steps
    totals["groups"] = len(groups)
    totals["rejected"] = len(rejected)

    def plain(d: dict[str, Any]) -> dict[str, Any]:
        return {k: (plain(v) if isinstance(v, dict) else v) for k, v in sorted(d.items())}

    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "storage": storage,
        "command": command,
        "config": config,
        "versions": package_versions(),
        "frames": frame_info or {},
        "sources": sources or {},
        "units": len(records),
        "shards": shards,
        "totals": totals,
        "by_split": plain(by["split"]),
        "by_task": plain(by["task"]),
        "by_dataset": plain(by["dataset"]),
        "by_split_task": plain(by_split_task),
        "rejected": rejected,
        **({"limits": limits} if limits is not None else {}),
    }


_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_COUNTS = ("episodes", "successes", "failures", "frames")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def manifest_problem(manifest: Any, out_dir: Path) -> str | None:
    """The first thing that makes a (perhaps hand-edited) manifest unusable, or None; checks what the
    commands rely on, so a bad manifest is one line, never a traceback further on."""
    if not isinstance(manifest, dict):
        return f"is a JSON {type(manifest).__name__}, not an object"
    if manifest.get("format") != FORMAT:
        return "is not a vlc dataset manifest (no \"format\": \"vlc-dataset\")"
    version = manifest.get("format_version")
    if not _is_int(version):
        return f"format_version is {version!r}, expected an integer"
    if version > FORMAT_VERSION:
        return f"has format version {version}; this vlcdata reads up to {FORMAT_VERSION}: upgrade vlc"
    if not isinstance(manifest.get("storage"), str):
        return "has no storage (webdataset or lerobot)"
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        return "has no shards list"
    for i, f in enumerate(shards):
        if not isinstance(f, dict):
            return f"shards[{i}] is not an object"
        if not isinstance(f.get("file"), str):
            return f"shards[{i}] has no file"
        try:
            checked_path(out_dir, f["file"])
        except UnsafePath as exc:
            return f"shards[{i}]: {exc}"
        if not isinstance(f.get("sha256"), str) or not _SHA256.match(f["sha256"]):
            return f"shards[{i}] ({f['file']}) has no sha256 checksum"
        for k in ("bytes", "episodes"):
            if not _is_int(f.get(k)):
                return f"shards[{i}] ({f['file']}) has no {k} count"
    totals = manifest.get("totals")
    if not isinstance(totals, dict) or not all(_is_int(totals.get(k)) for k in _COUNTS):
        return f"totals must hold the counts {', '.join(_COUNTS)}"
    for group in ("by_split", "by_task", "by_dataset"):
        table = manifest.get(group, {})
        if not isinstance(table, dict) or not all(isinstance(c, dict) and all(_is_int(c.get(k, 0)) for k in _COUNTS)
                                                  for c in table.values()):
            return f"{group} must map names to counts"
    frames = manifest.get("frames", {})
    if not isinstance(frames, dict) or not all(frames.get(k) is None or _is_int(frames[k])
                                               for k in ("stored_frames", "height", "width")):
        return "frames must hold stored_frames, height and width as integers"
    if not isinstance(manifest.get("rejected", []), list):
        return "rejected must be a list"
    return None


def read_manifest(out_dir: Path) -> dict[str, Any]:
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise UserError(f"{out_dir} has no {MANIFEST}: not a vlc dataset, or its run has not finished")
    try:
        manifest = safejson.load_file(path)
    except DataError as exc:
        raise UserError(str(exc)) from None
    problem = manifest_problem(manifest, Path(out_dir))
    if problem:
        raise UserError(f"{path} {problem}")
    return manifest
