"""Validation of the critic during training: model selection (video->text CE), AUROC, and the collapse check.

Collapse check. A critic can lower its training loss while its score stops depending on the video: the
score becomes a function of the frame position only (it rises with t whatever the content, which also
zeroes the sequential ranking term). Two spreads tell it apart, both on the validation videos:

- video spread: for one caption, the standard deviation of the final score S(v_1:T, c) across all
  validation videos v, averaged over the captions. It is what the contrastive loss and every evaluation
  (AUROC, 1-of-N ranking, the RL reward's end value) work with.
- time spread: for a captioned success v with its own caption c, the standard deviation of S(v_1:t, c)
  across its valid steps t, averaged over the successes.

`video_dependence` = video spread / time spread. A learning critic separates videos at least about as much
as it moves along one video (measured: >= 0.5 once the AUROC passes 0.7 on MW40, see
docs/critic-learning.md); a collapsed one gives the same curve to every video (measured 0.01-0.1).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from vlcmodel import losses
from vlcmodel.metrics import auroc
from vlcmodel.model import VideoLanguageCritic
from vlcmodel.preprocess import pixels_from_uint8

COLLAPSE_THRESHOLD = 0.2  # video_dependence below this: the scores hardly depend on the video
_EPS = 1e-12


def caption_targets(captions: list[str | None], success: Tensor) -> tuple[list[str], Tensor]:
    """Unique captions of captioned successes, and each video's caption index (-1: a negative-only video)."""
    unique: dict[str, int] = {}
    positive = []
    for cap, ok in zip(captions, success.tolist(), strict=True):
        if cap is not None and ok:
            positive.append(unique.setdefault(cap, len(unique)))
        else:
            positive.append(-1)
    return list(unique), torch.tensor(positive, dtype=torch.long)


def score_spreads(final: Tensor, own_curves: Tensor, own_mask: Tensor) -> dict[str, float]:
    """final [C, V] final scores of every caption x video; own_curves [N, T] each success with its caption.

    Returns video_spread, time_spread and their ratio video_dependence (see the module docstring).
    """
    video_spread = final.float().std(dim=1, unbiased=False).mean().item() if final.shape[1] > 1 else 0.0
    spreads = []
    for curve, m in zip(own_curves.float(), own_mask.bool(), strict=True):
        valid = curve[m]
        if valid.numel() > 1:
            spreads.append(valid.std(unbiased=False).item())
    time_spread = float(np.mean(spreads)) if spreads else 0.0
    ratio = video_spread / time_spread if time_spread > _EPS else (0.0 if video_spread <= _EPS else float("inf"))
    return {"val_video_spread": video_spread, "val_time_spread": time_spread, "val_video_dependence": ratio}


def collapse_warning(metrics: dict[str, float], step: int) -> str | None:
    """A plain-words warning when validation shows that the scores stopped depending on the video."""
    ratio = metrics.get("val_video_dependence")
    if ratio is None or ratio >= COLLAPSE_THRESHOLD:
        return None
    return (f"warning: step {step}: the critic's scores hardly depend on the video. Final scores vary by "
            f"{metrics['val_video_spread']:.3g} across validation videos for one caption but by "
            f"{metrics['val_time_spread']:.3g} along one video (video_dependence {ratio:.2f} < "
            f"{COLLAPSE_THRESHOLD}): it scores frame positions, not what happens. See docs/critic-learning.md.")


@torch.no_grad()
def validate(critic: VideoLanguageCritic, loader: Any, device: torch.device, limit: int | None,
             autocast: Any) -> dict[str, float]:
    """Video->text cross-entropy over the validation captions (model selection), success-vs-failure AUROC,
    and the collapse check (`score_spreads`).

    Every video's final score is computed against every unique caption; a failure is scored with the
    caption of its task (taken from the successes of that task) for the AUROC.
    """
    was_training = critic.training
    critic.eval()
    feats, masks, captions, success, tasks = [], [], [], [], []
    for batch in loader:
        with autocast():
            feats.append(critic.encode_frames(pixels_from_uint8(batch["frames"].to(device))).float())
        masks.append(batch["mask"].to(device))
        captions += batch["caption"]
        success += batch["success"].tolist()
        tasks += batch["task"]
        if limit and len(captions) >= limit:
            break
    critic.train(was_training)
    if not captions:
        return {}
    frames, mask = torch.cat(feats), torch.cat(masks)
    unique, positive = caption_targets(captions, torch.tensor(success))
    if not unique:
        return {"val_videos": float(len(captions))}
    task_caption = {t: p for t, p in zip(tasks, positive.tolist(), strict=True) if p >= 0}
    positive = positive.to(device)
    vids = torch.nonzero(positive >= 0).squeeze(1)
    with autocast():
        text = critic.encode_text(unique).float()
        final, own = [], []
        for v0 in range(0, frames.shape[0], 64):
            s = critic.score_matrix(text, frames[v0:v0 + 64], mask[v0:v0 + 64]).float()
            final.append(losses.final_scores(s, mask[v0:v0 + 64]))
            chunk = vids[(vids >= v0) & (vids < v0 + 64)]
            own.append(s[positive[chunk], chunk - v0])
    final_scores = torch.cat(final, 1)  # [C, V]
    logits = final_scores * losses.temperature(critic.logit_scale.float())
    caps = positive[vids]
    ce = torch.nn.functional.cross_entropy(logits[:, vids].t(), caps).item()
    acc = (logits[:, vids].argmax(0) == caps).float().mean().item()
    metrics = {"val_v2t_ce": ce, "val_v2t_acc": acc, "val_videos": float(len(captions)),
               "val_captions": float(len(unique))}
    metrics.update(score_spreads(final_scores, torch.cat(own), mask[vids]))
    labelled = [(final_scores[task_caption[t], v].item(), ok)
                for v, (t, ok) in enumerate(zip(tasks, success, strict=True)) if t in task_caption]
    scores_, labels = [s for s, _ in labelled], [bool(ok) for _, ok in labelled]
    if any(labels) and not all(labels):
        metrics["val_auroc"] = auroc(np.asarray(scores_), np.asarray(labels))
    return metrics
