"""Which caption each video of a batch belongs to, built on the host (no device sync in the training step).

With several processes the bookkeeping is global: every rank learns every rank's captions (one small
object all-gather per step), so caption c means the same caption on every rank and the contrastive loss
sees the global batch of `world x batch_size` videos against all its captions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


def caption_targets(captions: list[str | None], success: Tensor | list[bool]) -> tuple[list[str], Tensor]:
    """Unique captions of captioned successes, and each video's caption index (-1: a negative-only video)."""
    flags = success.tolist() if isinstance(success, Tensor) else list(success)
    unique: dict[str, int] = {}
    positive = []
    for cap, ok in zip(captions, flags, strict=True):
        if cap is not None and ok:
            positive.append(unique.setdefault(cap, len(unique)))
        else:
            positive.append(-1)
    return list(unique), torch.tensor(positive, dtype=torch.long)


@dataclass
class BatchTargets:
    """Index tensors of one (global) batch; `local` is this rank's slice [start, start + size) of the videos.

    positive [V]: caption index per video of the global batch (-1: failure); vids/caps [P]: the captioned
    videos of the global batch and their captions; local_vids/local_caps [N]: this rank's captioned videos
    (indices into its own videos) and their global captions.
    """

    unique: list[str]
    positive: Tensor
    vids: Tensor
    caps: Tensor
    local_vids: Tensor
    local_caps: Tensor
    num_videos: int

    @property
    def num_positives(self) -> int:
        return int(self.vids.shape[0])

    def to(self, device: torch.device) -> BatchTargets:
        """One pinned host buffer, one non-blocking copy (the step does not wait for it)."""
        parts = [self.positive, self.vids, self.caps, self.local_vids, self.local_caps]
        if device.type == "cpu":
            return self
        flat = torch.cat(parts)
        if torch.cuda.is_available():
            flat = flat.pin_memory()
        flat = flat.to(device, non_blocking=True)
        out = list(flat.split([p.shape[0] for p in parts]))
        return BatchTargets(self.unique, *out, num_videos=self.num_videos)


def batch_targets(per_rank: list[tuple[list[str | None], list[bool]]], rank: int = 0) -> BatchTargets:
    """Global targets from every rank's (captions, success flags), in rank order; rank: whose slice is local."""
    captions = [c for caps, _ in per_rank for c in caps]
    flags = [bool(f) for _, fl in per_rank for f in fl]
    unique, positive = caption_targets(captions, flags)
    pos = positive.numpy()
    vids = np.flatnonzero(pos >= 0)
    start = sum(len(caps) for caps, _ in per_rank[:rank])
    size = len(per_rank[rank][0])
    local = vids[(vids >= start) & (vids < start + size)]
    return BatchTargets(unique, positive, torch.from_numpy(vids).long(), torch.from_numpy(pos[vids]).long(),
                        torch.from_numpy(local - start).long(), torch.from_numpy(pos[local]).long(), len(captions))
