"""Caption variety as data: each training caption replaced, per sample, by one of its task's paraphrases.

A manifest (`manifests/metaworld_paraphrases.json`) lists rephrasings per Meta-World task name; a caption is
matched to its task through the catalog (`manifests/metaworld.json`), so the shards need not change. The catalog
caption stays one of the choices. Why: a text tower tuned on one phrasing per task learns 40 strings; several
phrasings of the same motion ask it for what they share (docs/critic-learning.md, levers).
"""

from __future__ import annotations

from pathlib import Path

import torch

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError


def load_paraphrases(path: str | Path) -> dict[str, list[str]]:
    """{catalog caption: [catalog caption, paraphrase, ...]} from a manifest of {"paraphrases": {task: [...]}}."""
    from vlcdata.sim.metaworld import task_catalog

    try:
        doc = safejson.load_file(Path(path))
    except (DataError, OSError) as exc:
        raise UserError(f"--paraphrases {path}: {exc}") from None
    table = doc.get("paraphrases") if isinstance(doc, dict) else None
    if not isinstance(table, dict):
        raise UserError(f"--paraphrases {path}: no \"paraphrases\" object of task -> list of captions")
    tasks = task_catalog()["tasks"]
    out: dict[str, list[str]] = {}
    for task, phrases in table.items():
        if task not in tasks:
            raise UserError(f"--paraphrases {path}: unknown task {task!r}")
        if not isinstance(phrases, list) or not all(isinstance(p, str) and p.strip() for p in phrases):
            raise UserError(f"--paraphrases {path}: {task} must list non-empty captions")
        own = tasks[task]["caption"]
        out[own] = [own] + [p for p in phrases if p != own]
    return out


def paraphrase(captions: list[str | None], table: dict[str, list[str]],
               generator: torch.Generator | None = None) -> list[str | None]:
    """Each caption with a paraphrase list replaced by a uniform draw from it (the original included)."""
    draws = torch.rand(len(captions), generator=generator).tolist()
    out: list[str | None] = []
    for cap, u in zip(captions, draws, strict=True):
        choices = table.get(cap) if cap is not None else None
        out.append(choices[int(u * len(choices))] if choices else cap)
    return out
