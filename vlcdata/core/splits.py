"""Which split an episode goes to, and the name of the rule that put it there (recorded in the manifest).

Ingested sources keep their own split by default (RLDS train/val/test, LeRobot `splits`): `SOURCE_SPLITS`.
Re-splitting is opt-in (`--val-fraction F`): a deterministic fraction F of the *train* episodes, chosen by
a hash of the key, moves to val (`hash_split`; the source's val/test stay), one rule for every source so a
key lands in the same split whichever source (or rerun) produced it. Meta-World generation has no source
split: it assigns round(n * F) of each (task, kind)'s slots to val by a seeded draw (`seeded_slots_rule`).
"""

from __future__ import annotations

import hashlib

TRAIN, VAL = "train", "val"
SOURCE_SPLITS = "source"  # every episode keeps the split its source gave it


def split_rule(val_fraction: float) -> str:
    """The manifest's name for how an ingest assigned splits."""
    if val_fraction <= 0:
        return SOURCE_SPLITS
    return f"source, then hash: {val_fraction:g} of train moved to val by key hash"


def seeded_slots_rule(val_fraction: float, split_name: str | None) -> str:
    """The manifest's name for how Meta-World generation assigned splits (it has no source split)."""
    if split_name:
        return f"all {split_name} (--split)"
    return f"seeded: round(n * {val_fraction:g}) of each task and kind's episode slots to val"


def key_fraction(key: str) -> float:
    """A stable number in [0, 1) for a key (the first 8 bytes of its sha256)."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2**64


def hash_split(key: str, val_fraction: float, split: str = TRAIN) -> str:
    """`split`, except that a deterministic `val_fraction` of train keys (by key hash) moves to val."""
    if split != TRAIN or val_fraction <= 0:
        return split
    return VAL if key_fraction(key) < val_fraction else split
