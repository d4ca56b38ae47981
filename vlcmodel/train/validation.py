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

from vlcmodel.model.critic import VideoLanguageCritic
from vlcmodel.model.preprocess import pixels_from_uint8
from vlcmodel.train import losses
from vlcmodel.train.metrics import auroc
from vlcmodel.train.targets import caption_targets

COLLAPSE_THRESHOLD = 0.2  # video_dependence below this: the scores hardly depend on the video
_EPS = 1e-12


def score_spreads(final: Tensor, own_curves: Tensor, own_mask: Tensor) -> dict[str, float]:
    """final [C, V] final scores of every caption x video; own_curves [N, T] each success with its caption.

    Returns video_spread, time_spread and their ratio video_dependence (see the module docstring).
    """
    video_spread = final.float().std(dim=1, unbiased=False).mean().item() if final.shape[1] > 1 else 0.0
    curves, m = own_curves.float(), own_mask.bool()
    n = m.sum(1)
    w = m.to(curves.dtype)
    mean = (curves * w).sum(1) / n.clamp(min=1)
    std = (((curves - mean[:, None]) ** 2 * w).sum(1) / n.clamp(min=1)).sqrt()
    multi = n > 1
    time_spread = std[multi].mean().item() if bool(multi.any()) else 0.0  # one host copy, not one per video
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
def encode_validation(critic: VideoLanguageCritic, loader: Any, device: torch.device, limit: int | None,
                      autocast: Any) -> dict[str, Any]:
    """This rank's share of the validation videos: frame features (fp32, on the host) and their labels."""
    was_training = critic.training
    critic.eval()
    feats, masks, captions, success, tasks = [], [], [], [], []
    for batch in loader:
        with autocast():
            feats.append(critic.encode_frames(pixels_from_uint8(batch["frames"].to(device, non_blocking=True))))
        masks.append(batch["mask"])
        captions += batch["caption"]
        success += batch["success"].tolist()
        tasks += batch["task"]
        if limit and len(captions) >= limit:
            break
    critic.train(was_training)
    features = torch.cat(feats).float().cpu() if feats else torch.zeros(0)
    mask = torch.cat(masks).bool() if masks else torch.zeros(0, dtype=torch.bool)
    return {"features": features, "mask": mask, "caption": captions, "success": success, "task": tasks}


def merge_encoded(parts: list[dict[str, Any]], limit: int | None = None) -> dict[str, Any]:
    """The encoded shares of every rank as one set (the first `limit` videos, rank by rank)."""
    parts = [p for p in parts if p["caption"]]
    if not parts:
        return {"features": torch.zeros(0), "mask": torch.zeros(0, dtype=torch.bool), "caption": [], "success": [],
                "task": []}
    out = {"features": torch.cat([p["features"] for p in parts]), "mask": torch.cat([p["mask"] for p in parts]),
           "caption": [c for p in parts for c in p["caption"]], "success": [s for p in parts for s in p["success"]],
           "task": [t for p in parts for t in p["task"]]}
    if limit:
        out = {k: v[:limit] for k, v in out.items()}
    return out


@torch.no_grad()
def validation_metrics(critic: VideoLanguageCritic, encoded: dict[str, Any], device: torch.device,
                       autocast: Any) -> dict[str, float]:
    """Metrics of encoded validation videos. The temporal pass runs in fp32 (no autocast): validation picks
    `best/` on these scores, and bf16 would round neighbouring scores together (ties in the AUROC)."""
    captions, success, tasks = encoded["caption"], encoded["success"], encoded["task"]
    if not captions:
        return {}
    unique, positive = caption_targets(captions, success)
    if not unique:
        return {"val_videos": float(len(captions))}
    was_training = critic.training
    critic.eval()
    frames, mask = encoded["features"].to(device), encoded["mask"].to(device)
    pos = positive.numpy()
    task_caption = {t: int(p) for t, p in zip(tasks, pos, strict=True) if p >= 0}
    vids_np = np.flatnonzero(pos >= 0)
    positive, vids = positive.to(device), torch.from_numpy(vids_np).to(device)
    with autocast():
        text = critic.encode_text(unique)
    text = text.float()
    final, own = [], []
    for v0 in range(0, frames.shape[0], 64):
        s = critic.score_matrix(text, frames[v0:v0 + 64], mask[v0:v0 + 64]).float()
        final.append(losses.final_scores(s, mask[v0:v0 + 64]))
        chunk = vids_np[(vids_np >= v0) & (vids_np < v0 + 64)]
        chunk_t = torch.from_numpy(chunk).to(device)
        own.append(s[positive[chunk_t], chunk_t - v0])
    critic.train(was_training)
    final_scores = torch.cat(final, 1)  # [C, V]
    logits = final_scores * losses.temperature(critic.logit_scale.float())
    caps = positive[vids]
    ce = torch.nn.functional.cross_entropy(logits[:, vids].t(), caps)
    acc = (logits[:, vids].argmax(0) == caps).float().mean()
    labelled = [(task_caption[t], v, bool(ok)) for v, (t, ok) in enumerate(zip(tasks, success, strict=True))
                if t in task_caption]
    picked = final_scores[[c for c, _, _ in labelled], [v for _, v, _ in labelled]].cpu().numpy()  # one copy
    metrics = {"val_v2t_ce": ce.item(), "val_v2t_acc": acc.item(), "val_videos": float(len(captions)),
               "val_captions": float(len(unique))}
    metrics.update(score_spreads(final_scores, torch.cat(own), mask[vids]))
    labels = np.asarray([ok for _, _, ok in labelled], dtype=bool)
    if labels.any() and not labels.all():
        metrics["val_auroc"] = auroc(picked.astype(np.float64), labels)
    return metrics


def validate(critic: VideoLanguageCritic, loader: Any, device: torch.device, limit: int | None,
             autocast: Any) -> dict[str, float]:
    """Video->text cross-entropy over the validation captions (model selection), success-vs-failure AUROC,
    and the collapse check (`score_spreads`), in one process.

    Every video's final score is computed against every unique caption; a failure is scored with the
    caption of its task (taken from the successes of that task) for the AUROC. The trainer with several
    processes encodes a share of the videos on every rank and merges them (`merge_encoded`) instead.
    """
    return validation_metrics(critic, encode_validation(critic, loader, device, limit, autocast), device, autocast)
