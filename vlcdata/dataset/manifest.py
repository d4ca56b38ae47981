"""manifest.json: what a dataset directory holds, assembled from per-unit completion records.

Completion records live in `OUT/.vlcdata/done/{unit:06d}.json`; each lists the files its unit wrote,
a summary of every episode and the items it rejected. The manifest is a pure function of the records,
so an interrupted run resumed later assembles exactly the manifest of an uninterrupted one.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from importlib import metadata
from pathlib import Path
from typing import Any

from vlcdata.core.errors import UserError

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
    }


def read_manifest(out_dir: Path) -> dict[str, Any]:
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise UserError(f"{out_dir} has no {MANIFEST}: not a vlc dataset, or its run has not finished")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if manifest.get("format") != FORMAT:
        raise UserError(f"{path} is not a vlc dataset manifest")
    if manifest.get("format_version", 0) > FORMAT_VERSION:
        raise UserError(f"{path} has format version {manifest['format_version']}; this vlcdata reads up to "
                        f"{FORMAT_VERSION}: upgrade vlc")
    return manifest
