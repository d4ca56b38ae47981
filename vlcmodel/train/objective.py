"""The training objective: critic + loss in one module, so that DDP's gradient sync sees every parameter.

With several processes the vlc objective is global, as in CLIP: every rank scores its own videos against
the captions of the whole global batch, and the final scores are all-gathered with gradients, so the
contrastive negatives are all `world x batch_size` videos (`losses.global_vlc_loss`). LOReL stays per rank.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor, nn

from vlcdata.core.errors import UserError
from vlcmodel.model.critic import VideoLanguageCritic
from vlcmodel.train import losses
from vlcmodel.train.caption_negatives import CaptionBank, nearest_captions
from vlcmodel.train.distributed import gather_objects, gather_with_grad
from vlcmodel.train.targets import batch_targets, caption_targets


class Objective(nn.Module):
    """critic + loss in one forward (what DDP wraps, so gradient sync sees every parameter)."""

    def __init__(self, critic: VideoLanguageCritic, objective: str, alpha: float, ranking: str = "absolute",
                 caption_negatives: int = 0, bank: list[str] | None = None) -> None:
        super().__init__()
        if objective not in ("vlc", "lorel"):
            raise UserError(f"unknown --objective {objective!r}; choose vlc or lorel")
        if ranking not in losses.RANKINGS:
            raise UserError(f"unknown --ranking {ranking!r}; choose {' or '.join(losses.RANKINGS)}")
        if caption_negatives and objective != "vlc":
            raise UserError("--caption-negatives works with --objective vlc (LOReL has no caption softmax)")
        self.critic, self.objective, self.alpha, self.ranking = critic, objective, alpha, ranking
        self.caption_negatives = caption_negatives
        self.bank = CaptionBank(bank)  # vlcmodel.train.caption_negatives (saved in the trainer's state)

    def forward(self, pixels: Tensor, mask: Tensor, captions: list[str | None], success: Tensor) -> dict[str, Tensor]:
        """success: a host tensor (its flags are read on the host, with the captions)."""
        if self.objective == "lorel":
            unique, positive = caption_targets(captions, success)
            text = self.critic.encode_text(unique or [""])
            return self._lorel(pixels, mask, text, positive.to(pixels.device, non_blocking=True), bool(unique))
        world = dist.get_world_size() if dist.is_initialized() else 1
        rank = dist.get_rank() if world > 1 else 0
        targets = batch_targets(gather_objects((list(captions), success.tolist()), world), rank).to(pixels.device)
        captions = targets.unique + self._negatives(targets.unique)  # extra rows: negatives without videos
        text = self.critic.encode_text(captions or [""])  # a dummy caption keeps every parameter in the graph
        scores = self.critic.score_matrix(text, self.critic.encode_frames(pixels), mask)
        if not targets.unique:
            return _zero_loss(scores.sum() + self.critic.logit_scale)
        return losses.global_vlc_loss(scores, self.critic.logit_scale, mask, targets, self.alpha, self.ranking,
                                      gather_with_grad)

    def _negatives(self, unique: list[str]) -> list[str]:
        """The batch captions' nearest bank captions (vlcmodel.train.caption_negatives); [] when off."""
        if not self.caption_negatives or not unique:
            return []
        self.bank.add(unique)
        with torch.no_grad():
            feats = self.critic.encode_text(self.bank.captions)
        return nearest_captions(feats[self.bank.positions(unique)], feats, self.bank.captions, set(unique),
                                self.caption_negatives)

    def _lorel(self, pixels: Tensor, mask: Tensor, text: Tensor, positive: Tensor,
               captioned: bool) -> dict[str, Tensor]:
        """LOReL: only the first and last valid frames are encoded (2-frame conditioning, and 6x less vision work)."""
        fwd_idx, _ = losses.lorel_pairs(mask)
        take = torch.arange(pixels.shape[0], device=pixels.device)[:, None]
        fwd = self.critic.encode_frames(pixels[take, fwd_idx])  # [V, 2, D]
        rev = fwd.flip(1)
        cross = self.critic.score_matrix(text, fwd)[..., -1]  # [C, V]
        if not captioned:
            return _zero_loss(cross.sum() + self.critic.logit_scale)
        own = text[positive.clamp(min=0)]
        rev_logits = self.critic.score_features(own, rev)[:, -1]
        pos_logits = cross[positive.clamp(min=0), torch.arange(pixels.shape[0], device=pixels.device)]
        out = losses.lorel_loss(pos_logits, rev_logits, cross, positive)
        out["loss"] = out["loss"] + self.critic.logit_scale * 0.0
        out["rank"] = out["loss"].detach() * 0.0
        return out


def _zero_loss(anchor: Tensor) -> dict[str, Tensor]:
    """A batch without captioned successes: a zero loss that still reaches every parameter (DDP)."""
    zero = anchor * 0.0
    return {"loss": zero, "ce": zero.detach(), "rank": zero.detach()}
