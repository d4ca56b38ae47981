"""Video rewinding (ReWiND, arXiv 2505.10911) as generated failures, a training-time augmentation.

A success played forward to a random frame k and then backward from there is a video of the same scene, the
same objects and the same first frames whose task progress falls: a failure the data did not have to record.
Appended to the batch as uncaptioned failures, such videos are negatives that share everything with a success
except the direction of the motion, which is what an unseen task's caption has to be read for (docs/
critic-learning.md, levers). Works on pixels [B, T, 3, S, S] and stored features [B, T, D] alike.
"""

from __future__ import annotations

import torch
from torch import Tensor


def rewind_indices(valid: int, k: int, length: int) -> list[int]:
    """Frame positions 0..k, then k-1 down to 0 (held at 0 if still short), cut to the video's valid length;
    positions past `valid` (padding) are copied as they are."""
    idx = list(range(k + 1)) + list(range(k - 1, -1, -1))
    idx = (idx + [0] * valid)[:valid]
    return idx + list(range(valid, length))


def rewind_batch(inputs: Tensor, mask: Tensor, captions: list[str | None], success: Tensor, rate: float,
                 generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, list[str | None], Tensor]:
    """The batch plus, for each captioned success of >= 3 valid frames chosen with probability `rate`, its
    rewound copy as an uncaptioned failure (the turning point k uniform in 1 .. valid - 2)."""
    if rate <= 0:
        return inputs, mask, captions, success
    counts = mask.long().sum(1).tolist()
    flags = success.tolist()
    draws = torch.rand(len(captions), generator=generator).tolist()
    turns = torch.rand(len(captions), generator=generator).tolist()
    rows, orders = [], []
    for i, (cap, ok, n) in enumerate(zip(captions, flags, counts, strict=True)):
        if cap is None or not ok or n < 3 or draws[i] >= rate:
            continue
        k = 1 + int(turns[i] * (n - 2))  # 1 .. n - 2: at least one frame forward and one back
        rows.append(i)
        orders.append(rewind_indices(n, k, inputs.shape[1]))
    if not rows:
        return inputs, mask, captions, success
    take = torch.tensor(rows, device=inputs.device)
    order = torch.tensor(orders, device=inputs.device)
    extra = inputs[take[:, None], order]
    return (torch.cat([inputs, extra]), torch.cat([mask, mask[take.to(mask.device)]]),
            list(captions) + [None] * len(rows), torch.cat([success, torch.zeros(len(rows), dtype=success.dtype)]))
