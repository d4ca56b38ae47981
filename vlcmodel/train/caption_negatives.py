"""Caption negatives without videos: each batch caption's nearest known captions join the video->text softmax.

Why. The critic reads a held-out caption as the nearest training caption (docs/critic-learning.md, issue 22):
"Open a door" lands next to "Close a door", because a sentence encoder weighs the objects over the verb. Grouped
batches hold 4 of the 40 training tasks, so "Open a drawer" and "Push and close a drawer" seldom share a batch,
and nothing teaches the critic that the verb flips the motion. Here every batch caption brings its K nearest
captions seen so far (cosine of the critic's own text features, no gradient) as extra rows of the score matrix:
rows without a positive video, so they enter only the video->text cross-entropy, as hard negatives.

The bank holds the captions of captioned successes in first-seen order. It is built from the global batch's
captions, so it is the same on every rank, and it is saved in the trainer's state so that a resumed run picks
the same negatives as an uninterrupted one.
"""

from __future__ import annotations

import torch
from torch import Tensor

MAX_BANK = 100_000  # captions kept (a bound on memory and on the per-step similarity work)


class CaptionBank:
    """The distinct captions seen so far, in first-seen order."""

    def __init__(self, captions: list[str] | None = None) -> None:
        self.captions: list[str] = []
        self._index: dict[str, int] = {}  # caption -> its position in `captions`
        self.add(captions or [])

    def add(self, captions: list[str]) -> None:
        for cap in captions:
            if cap not in self._index and len(self.captions) < MAX_BANK:
                self._index[cap] = len(self.captions)
                self.captions.append(cap)

    def positions(self, captions: list[str]) -> list[int]:
        """Where each (added) caption sits in the bank."""
        return [self._index[c] for c in captions]

    def __len__(self) -> int:
        return len(self.captions)


def nearest_captions(batch_feats: Tensor, bank_feats: Tensor, bank: list[str], exclude: set[str],
                     k: int) -> list[str]:
    """For each batch caption (rows of batch_feats), its k most similar bank captions not in `exclude`; the union
    in batch order, then by similarity (deterministic: ties go to the earlier bank entry)."""
    if k <= 0 or not bank:
        return []
    a = torch.nn.functional.normalize(batch_feats.float(), dim=-1)
    b = torch.nn.functional.normalize(bank_feats.float(), dim=-1)
    sims = (a @ b.t()).cpu()
    allowed = torch.tensor([c not in exclude for c in bank])
    sims[:, ~allowed] = float("-inf")
    out: list[str] = []
    chosen = set(exclude)
    for row in sims:
        taken = 0
        for j in torch.argsort(row, descending=True, stable=True).tolist():  # stable: ties keep bank order
            if taken == k or row[j] == float("-inf"):
                break
            if bank[j] not in chosen:
                chosen.add(bank[j])
                out.append(bank[j])
            taken += 1
    return out
