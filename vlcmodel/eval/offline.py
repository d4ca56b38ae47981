"""Offline metrics of a critic on held-out shards (no simulator, no RL).

- AUROC: success vs failure, of the final score S(v_1:T, c_task) (one pooled AUROC, and per task);
- caption retrieval R@1: for each successful video, is its own caption the best-scoring of all captions?
- monotonicity: Spearman correlation of S(v_1:t, c) with t over the 12 sampled frames of each success;
- group accuracy (VLMbench-style 1-of-N): within each `group` holding >= 1 success and >= 1 failure,
  is a success the highest-scoring episode?

Every video is encoded once (12 linspace frames over its distinct stored frames, as `vlcmodel score` does);
all captions are then scored against the cached features with the temporal transformer only.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch
from scipy.stats import spearmanr

from vlcdata import sampling
from vlcdata.errors import UserError
from vlcmodel.data import distinct_positions
from vlcmodel.losses import final_scores
from vlcmodel.metrics import auroc
from vlcmodel.preprocess import frames_to_pixels


@torch.inference_mode()
def encode_episodes(critic: Any, episodes: Iterable[Any], limit: int | None = None,
                    progress: Any = None) -> list[dict[str, Any]]:
    """Frame features [n, D] + mask + metadata of each stored episode."""
    out = []
    n = critic.config.max_frames
    for ep in episodes:
        if limit is not None and len(out) >= limit:
            break
        distinct = distinct_positions(ep.meta, ep.num_frames)
        idx, mask = sampling.eval_indices(len(distinct), n)
        pixels = frames_to_pixels(ep.frames(distinct[idx]), critic.image_size)[None].to(critic.device)
        feats = critic.encode_frames(pixels)[0]
        out.append({"key": ep.key, "task": ep.meta.get("task"), "caption": ep.meta.get("caption"),
                    "success": bool(ep.meta.get("success")), "group": ep.meta.get("group"),
                    "features": feats, "mask": torch.from_numpy(mask).to(critic.device)})
        if progress is not None:
            progress.update(1)
    return out


@torch.inference_mode()
def offline_metrics(critic: Any, videos: list[dict[str, Any]], task_captions: dict[str, str] | None = None,
                    batch: int = 256) -> dict[str, Any]:
    if not videos:
        raise UserError("no episodes in the shards")
    # caption of each task present: from its successes, else from the catalog (failures carry no caption);
    # retrieval ranks the captions of the tasks in these shards only
    captions: dict[str, str] = {}
    for v in videos:
        if v["caption"] and v["task"]:
            captions.setdefault(v["task"], v["caption"])
    for task in {v["task"] for v in videos if v["task"]} - set(captions):
        if task in (task_captions or {}):
            captions[task] = task_captions[task]
    unique = sorted(set(captions.values()) | {v["caption"] for v in videos if v["caption"]})
    if not unique:
        raise UserError("no caption in the shards (and none known for their tasks)")
    col = {c: i for i, c in enumerate(unique)}
    text = critic.encode_text(unique)  # [C, D]
    feats = torch.stack([v["features"] for v in videos])  # [V, n, D]
    masks = torch.stack([v["mask"] for v in videos])
    # all captions x all videos, in chunks of videos: [C, V, n] -> per-time and final scores
    per_time = torch.cat([critic.score_matrix(text, feats[i:i + batch], masks[i:i + batch]).float().cpu()
                          for i in range(0, len(videos), batch)], dim=1)
    final = final_scores(per_time, masks.cpu())  # [C, V]

    # a failure is scored with its group's caption when it has one (VLMbench: captions differ per variation),
    # else with its task's caption
    group_caption: dict[str, str] = {}
    for v in videos:
        if v["caption"] and v["group"] is not None:
            group_caption.setdefault(str(v["group"]), v["caption"])

    def caption_of(v: dict[str, Any]) -> str:
        if v["caption"]:
            return v["caption"]
        if v["group"] is not None and str(v["group"]) in group_caption:
            return group_caption[str(v["group"])]
        return captions.get(v["task"] or "", "")

    own = [col.get(caption_of(v), -1) for v in videos]
    result: dict[str, Any] = {"episodes": len(videos), "successes": int(sum(v["success"] for v in videos)),
                              "captions": len(unique)}
    # AUROC of final scores with the task's caption
    scored = [(final[c, i].item(), v["success"], v["task"]) for i, (v, c) in enumerate(zip(videos, own, strict=True))
              if c >= 0]
    labels = np.array([s for _, s, _ in scored], dtype=bool)
    values = np.array([x for x, _, _ in scored])
    result["auroc"] = auroc(values, labels) if labels.any() and (~labels).any() else None
    per_task: dict[str, dict[str, Any]] = {}
    for task in sorted({t for _, _, t in scored if t}):
        sel = np.array([t == task for _, _, t in scored])
        lab = labels[sel]
        per_task[task] = {"episodes": int(sel.sum()),
                          "auroc": auroc(values[sel], lab) if lab.any() and (~lab).any() else None}
    # retrieval R@1 (video -> caption) on successes
    succ = [i for i, v in enumerate(videos) if v["success"] and own[i] >= 0]
    hits = [int(final[:, i].argmax().item() == own[i]) for i in succ]
    result["retrieval_r1"] = float(np.mean(hits)) if hits and len(unique) > 1 else None
    # monotonicity on successes
    rhos = []
    for i in succ:
        n_valid = int(masks[i].sum())
        if n_valid >= 3:
            rho = spearmanr(np.arange(n_valid), per_time[own[i], i, :n_valid].numpy()).statistic
            if np.isfinite(rho):
                rhos.append(float(rho))
    result["monotonicity_spearman"] = float(np.mean(rhos)) if rhos else None
    for task, entry in per_task.items():
        t_succ = [k for k, i in enumerate(succ) if videos[i]["task"] == task]
        entry["retrieval_r1"] = float(np.mean([hits[k] for k in t_succ])) if t_succ and len(unique) > 1 else None
    # group (1-of-N) accuracy
    groups: dict[str, list[int]] = defaultdict(list)
    for i, v in enumerate(videos):
        if v["group"] is not None and own[i] >= 0:
            groups[str(v["group"])].append(i)
    correct, counted = 0, 0
    for members in groups.values():
        flags = [videos[i]["success"] for i in members]
        if any(flags) and not all(flags):
            best = max(members, key=lambda i: final[own[i], i].item())
            correct += int(videos[best]["success"])
            counted += 1
    result["group_accuracy"] = correct / counted if counted else None
    result["groups"] = counted
    result["per_task"] = per_task
    return result


def format_table(result: dict[str, Any]) -> str:
    def fmt(x: Any) -> str:
        return "-" if x is None else f"{100 * x:.1f}"

    lines = ["| task | episodes | AUROC | R@1 |", "| --- | ---: | ---: | ---: |"]
    for task, e in result["per_task"].items():
        lines.append(f"| {task} | {e['episodes']} | {fmt(e['auroc'])} | {fmt(e['retrieval_r1'])} |")
    lines.append(f"| **all** | {result['episodes']} | {fmt(result['auroc'])} | {fmt(result['retrieval_r1'])} |")
    rho = result["monotonicity_spearman"]
    lines.append("")
    lines.append(f"monotonicity (Spearman of score vs time on successes): {'-' if rho is None else f'{rho:.3f}'}")
    lines.append(f"group accuracy (1-of-N, {result['groups']} groups): {fmt(result['group_accuracy'])}")
    return "\n".join(lines)
