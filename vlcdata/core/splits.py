"""Which split an episode goes to, when a source re-splits its episodes (today: by a hash of the key).

One rule for every source, so a key lands in the same split whichever source (or rerun) produced it.
"""

from __future__ import annotations

import hashlib

TRAIN, VAL = "train", "val"


def key_fraction(key: str) -> float:
    """A stable number in [0, 1) for a key (the first 8 bytes of its sha256)."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2**64


def hash_split(key: str, val_fraction: float, split: str = TRAIN) -> str:
    """`split`, except that a deterministic `val_fraction` of train keys (by key hash) moves to val."""
    if split != TRAIN or val_fraction <= 0:
        return split
    return VAL if key_fraction(key) < val_fraction else split
