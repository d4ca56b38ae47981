"""Training objectives of the critic (paper Section 3; LOReL baseline of Appendix "Baseline implementations").

Conventions: a batch has V videos and C unique captions; `positive[v]` is the caption index of video v,
or -1 for a failure (no caption: an extra negative video for every caption, never a row of its own).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from vlcmodel.model.critic import last_valid_index
from vlcmodel.train.targets import BatchTargets

MAX_LOGIT_SCALE = 100.0


def temperature(logit_scale: Tensor) -> Tensor:
    """exp(logit_scale), clamped at 100 (CLIP)."""
    return logit_scale.exp().clamp(max=MAX_LOGIT_SCALE)


def final_scores(scores: Tensor, mask: Tensor) -> Tensor:
    """scores [C, V, T], mask [V, T] -> [C, V]: each video's score at its last valid frame."""
    idx = last_valid_index(mask).view(1, -1, 1).expand(scores.shape[0], -1, 1)
    return scores.gather(2, idx).squeeze(2)


def contrastive_loss(logits: Tensor, positive: Tensor, vids: Tensor | None = None,
                     caps: Tensor | None = None) -> Tensor:
    """Symmetric cross-entropy over the caption x video matrix `logits` [C, V] (already temperature-scaled).

    Text->video: for each captioned video v with caption c, softmax over videos in row c, where other
    videos sharing caption c are left out of the denominator (they are not negatives). Video->text:
    softmax over the C captions in column v. Both averaged over captioned videos, then over directions.
    """
    vids = torch.nonzero(positive >= 0).squeeze(1)
    if vids.numel() == 0:
        return logits.sum() * 0.0
    caps = positive[vids]
    rows = logits[caps]  # [P, V]: the row of each positive's caption
    same = positive[None, :] == caps[:, None]  # [P, V] videos with the same caption
    keep = ~same
    keep[torch.arange(len(vids)), vids] = True
    t2v = -(rows.gather(1, vids[:, None]).squeeze(1) - rows.masked_fill(~keep, float("-inf")).logsumexp(1))
    cols = logits[:, vids].t()  # [P, C]
    v2t = F.cross_entropy(cols, caps, reduction="none")
    return 0.5 * (t2v.mean() + v2t.mean())


def sequential_ranking_loss(paired: Tensor, mask: Tensor, alpha: float) -> Tensor:
    """(alpha / N) sum_i sum_t max(0, S(v_1:t, c_i) - S(v_1:t+1, c_i)) over N videos.

    paired [N, T]: each captioned success scored with its own caption; mask [N, T] valid frames;
    a pair (t, t+1) counts only when both frames are valid.
    """
    if paired.shape[0] == 0 or alpha == 0:
        return paired.sum() * 0.0
    valid = mask[:, 1:] & mask[:, :-1]
    drops = (paired[:, :-1] - paired[:, 1:]).clamp(min=0) * valid
    return alpha * drops.sum() / paired.shape[0]


RANKINGS = ("absolute", "relative")


def relative_curves(scores: Tensor, mask: Tensor, positive: Tensor) -> Tensor:
    """Each captioned success's curve with its caption minus, at every t, the mean curve of the batch's other
    videos under that caption: [N, T]. A score that only rises with the frame position cancels out here."""
    vids = torch.nonzero(positive >= 0).squeeze(1)
    rows = scores[positive[vids]]  # [N, V, T]
    others = mask[None, :, :].expand(len(vids), -1, -1).clone()
    others[torch.arange(len(vids)), vids] = False
    weight = others.to(rows.dtype)
    baseline = (rows * weight).sum(1) / weight.sum(1).clamp(min=1.0)
    return rows[torch.arange(len(vids)), vids] - baseline


def vlc_loss(scores: Tensor, logit_scale: Tensor, mask: Tensor, positive: Tensor,
             alpha: float = 33.0, ranking: str = "absolute") -> dict[str, Tensor]:
    """The paper's objective: contrastive (final-step scores) + alpha-weighted sequential ranking.

    ranking "absolute" ranks S(v_1:t, c) itself (the paper); "relative" ranks the success's lead over the
    batch's other videos under its caption (`relative_curves`), which a position-only score cannot satisfy.
    """
    logits = final_scores(scores, mask) * temperature(logit_scale)
    ce = contrastive_loss(logits, positive)
    vids = torch.nonzero(positive >= 0).squeeze(1)
    if ranking == "relative" and scores.shape[1] > 1:
        paired = relative_curves(scores, mask, positive)
    else:
        paired = scores[positive[vids], vids]  # [N, T]
    rank = sequential_ranking_loss(paired, mask[vids], alpha)
    return {"loss": ce + rank, "ce": ce.detach(), "rank": rank.detach()}


Gather = Callable[[Tensor], Tensor]


def _identity(t: Tensor) -> Tensor:
    return t


def global_vlc_loss(scores: Tensor, logit_scale: Tensor, mask: Tensor, targets: BatchTargets, alpha: float = 33.0,
                    ranking: str = "absolute", gather: Gather = _identity) -> dict[str, Tensor]:
    """`vlc_loss` of the global batch, from this rank's columns: scores [C, V_local, T] of every global caption
    against this rank's videos. `gather` concatenates every rank's tensor along dim 0 with gradients
    (`vlcmodel.train.distributed.gather_with_grad`); one process: the identity, and this equals `vlc_loss`.

    Only [C, V_local] final scores, [C, T] sums and one scalar travel; no index is computed on the device.
    """
    logits = gather((final_scores(scores, mask) * temperature(logit_scale)).t().contiguous()).t()  # [C, V]
    ce = contrastive_loss(logits, targets.positive, targets.vids, targets.caps)
    own = scores[targets.local_caps, targets.local_vids]  # [N_local, T]
    own_mask = mask[targets.local_vids]
    if ranking == "relative" and targets.num_videos > 1:
        weight = mask.to(scores.dtype)  # [V_local, T]
        sums = gather((scores * weight[None]).sum(1)[None]).sum(0)  # [C, T] over the global batch
        counts = gather(weight.sum(0)[None]).sum(0)  # [T]
        mine = weight[targets.local_vids]
        baseline = (sums[targets.local_caps] - own * mine) / (counts[None] - mine).clamp(min=1.0)
        own = own - baseline
    if alpha == 0 or targets.num_positives == 0:
        rank = own.sum() * 0.0
    else:
        valid = own_mask[:, 1:] & own_mask[:, :-1]
        drops = ((own[:, :-1] - own[:, 1:]).clamp(min=0) * valid).sum()
        rank = alpha * gather(drops[None]).sum() / targets.num_positives
    return {"loss": ce + rank, "ce": ce.detach(), "rank": rank.detach()}


def lorel_pairs(mask: Tensor) -> tuple[Tensor, Tensor]:
    """2-frame conditioning: positions (first, last valid) and the reversed pair (last, first), each [V, 2]."""
    last = last_valid_index(mask)
    first = torch.zeros_like(last)
    return torch.stack([first, last], 1), torch.stack([last, first], 1)


def lorel_loss(pos_logits: Tensor, rev_logits: Tensor, cross_logits: Tensor, positive: Tensor) -> dict[str, Tensor]:
    """LOReL's binary classification: (video, own caption) = 1; reversed video, or another caption's video = 0.

    pos_logits [V]: each video with its own caption (captioned videos used); rev_logits [V]: the
    reversed 2-frame video with its own caption; cross_logits [C, V]: every caption x every forward
    video; entries where the video is not a positive of that caption are negatives (failures included).
    """
    vids = torch.nonzero(positive >= 0).squeeze(1)
    if vids.numel() == 0:
        return {"loss": cross_logits.sum() * 0.0, "ce": cross_logits.sum().detach() * 0.0}
    pos = F.binary_cross_entropy_with_logits(pos_logits[vids], torch.ones_like(pos_logits[vids]))
    rev = F.binary_cross_entropy_with_logits(rev_logits[vids], torch.zeros_like(rev_logits[vids]))
    caps = torch.arange(cross_logits.shape[0], device=cross_logits.device)
    neg_mask = positive[None, :] != caps[:, None]
    terms = [pos, rev]
    if neg_mask.any():
        negs = cross_logits[neg_mask]
        terms.append(F.binary_cross_entropy_with_logits(negs, torch.zeros_like(negs)))
    loss = sum(terms) / len(terms)
    return {"loss": loss, "ce": loss.detach()}
