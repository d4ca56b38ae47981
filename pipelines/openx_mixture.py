"""`python -m pipelines.openx_mixture`: the `openx` recipe's `--mixture` file, one entry per ingested dataset.

It only arranges facts: which datasets the ingest stored (its manifest's `by_dataset`) and their weights
(manifests/openx_mixture.yaml, Octo's magic soup). Each entry is the ingest's shards filtered to one source
dataset, so one ingest directory serves the whole mixture.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

from vlcdata.core.fsutil import atomic_write_text


def build_mixture(manifest: dict[str, Any], weights: dict[str, Any], shards: str) -> dict[str, Any]:
    """The mixture document: every dataset with stored successes, weighted (x its episodes if asked)."""
    table, default = weights.get("weights") or {}, float(weights.get("default_weight", 1.0))
    scale = bool(weights.get("scale_by_episodes", False))
    entries = []
    for name, counts in sorted((manifest.get("by_dataset") or {}).items()):
        episodes, successes = int(counts.get("episodes", 0)), int(counts.get("successes", 0))
        if successes == 0:  # nothing to caption: it could only ever be a negative
            continue
        weight = float(table.get(name, default)) * (episodes if scale else 1)
        entries.append({"name": name, "shards": shards, "datasets": [name], "weight": weight})
    if not entries:
        raise SystemExit("error: the ingest stored no dataset with captioned episodes: nothing to mix")
    total = sum(e["weight"] for e in entries)
    for e in entries:
        e["weight"] = round(e["weight"] / total, 12)
    return {"datasets": entries}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.openx_mixture", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="the ingest's output directory (manifest.json, train-*.tar)")
    ap.add_argument("--weights", default=str(Path(__file__).resolve().parents[1] / "manifests" /
                                             "openx_mixture.yaml"))
    ap.add_argument("--out", required=True, help="where the mixture YAML goes")
    args = ap.parse_args(argv)
    data = Path(args.data)
    try:
        manifest = json.loads((data / "manifest.json").read_text())
        weights = yaml.safe_load(Path(args.weights).read_text())
    except (OSError, ValueError, yaml.YAMLError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    doc = build_mixture(manifest, weights, str(data / "train-*.tar"))
    atomic_write_text(Path(args.out), yaml.safe_dump(doc, sort_keys=False))
    print(f"wrote {args.out}: {len(doc['datasets'])} datasets")
    return 0


if __name__ == "__main__":
    sys.exit(main())
