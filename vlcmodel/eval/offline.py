"""Offline metrics of a critic on held-out shards (no simulator, no RL), beside the motion rule and chance.

- AUROC: success vs failure, of the final score S(v_1:T, c) (one pooled AUROC, and per task);
- caption retrieval R@1: for each successful video, is its own caption the best-scoring of all captions?
- monotonicity: Spearman correlation of S(v_1:t, c) with t over the 12 sampled frames of each success;
- group accuracy (VLMbench-style 1-of-N): within each `group` holding >= 1 success and >= 1 failure,
  does a success score strictly higher than every failure?

Each episode is scored with the caption `vlcmodel.reward.captions.ScoringCaptions` picks from these shards;
episodes left without one are left out of every metric (and counted). The motion rule
(`vlcmodel.eval.baselines`) is evaluated on exactly the same episodes and frames.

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

from vlcdata.core import sampling
from vlcdata.core.errors import UserError
from vlcmodel.eval.baselines import MOTION_NAME, motion_score
from vlcmodel.model.preprocess import pixels_from_uint8, resize_crop_uint8
from vlcmodel.reward.captions import ScoringCaptions
from vlcmodel.train.losses import final_scores
from vlcmodel.train.metrics import auroc


@torch.inference_mode()
def encode_episodes(critic: Any, episodes: Iterable[Any], limit: int | None = None,
                    progress: Any = None) -> list[dict[str, Any]]:
    """Frame features [n, D] + mask + motion score + metadata of each stored episode."""
    out = []
    n = critic.config.max_frames
    for ep in episodes:
        if limit is not None and len(out) >= limit:
            break
        positions, mask = sampling.eval_positions(ep.meta, ep.num_frames, n)
        frames = resize_crop_uint8(ep.frames(positions), critic.image_size)
        feats = critic.encode_frames(pixels_from_uint8(torch.from_numpy(frames))[None].to(critic.device))[0]
        out.append({"key": ep.key, "task": ep.meta.get("task"), "caption": ep.meta.get("caption"),
                    "success": bool(ep.meta.get("success")), "group": ep.meta.get("group"),
                    "source": ep.meta.get("source"), "motion": motion_score(frames, mask),
                    "features": feats, "mask": torch.from_numpy(mask).to(critic.device)})
        if progress is not None:
            progress.update(1)
    return out


def success_auroc(values: np.ndarray, labels: np.ndarray, tasks: list[Any]) -> tuple[float | None, dict[str, Any]]:
    """Pooled AUROC and {task: {"episodes", "auroc"}} (None where a task lacks successes or failures)."""
    def one(v: np.ndarray, lab: np.ndarray) -> float | None:
        return auroc(v, lab) if lab.any() and (~lab).any() else None

    per_task = {}
    for task in sorted({t for t in tasks if t}):
        sel = np.array([t == task for t in tasks])
        per_task[task] = {"episodes": int(sel.sum()), "auroc": one(values[sel], labels[sel])}
    return one(values, labels), per_task


def group_accuracy(values: np.ndarray, labels: np.ndarray, groups: list[Any]) -> dict[str, Any]:
    """1-of-N accuracy over groups with both outcomes, and chance (share of successes, 1/N for one success)."""
    members: dict[str, list[int]] = defaultdict(list)
    for i, g in enumerate(groups):
        if g is not None:
            members[str(g)].append(i)
    correct, chance, episodes = [], [], 0
    for idx in members.values():
        lab = labels[idx]
        if lab.any() and not lab.all():
            correct.append(values[idx][lab].max() > values[idx][~lab].max())
            chance.append(lab.mean())
            episodes += len(idx)
    return {"group_accuracy": float(np.mean(correct)) if correct else None, "groups": len(correct),
            "episodes": episodes, "chance": float(np.mean(chance)) if chance else None}


@torch.inference_mode()
def offline_metrics(critic: Any, videos: list[dict[str, Any]], batch: int = 256) -> dict[str, Any]:
    if not videos:
        raise UserError("no episodes in the shards")
    captions = ScoringCaptions(videos)
    chosen = [captions.lookup(v) for v in videos]
    kept = [i for i, c in enumerate(chosen) if c]
    if not kept:
        raise UserError("no caption in the shards (and none known for their tasks)")
    left_out = [v for v, c in zip(videos, chosen, strict=True) if not c]
    videos, chosen = [videos[i] for i in kept], [chosen[i] for i in kept]
    unique = sorted(set(chosen))
    col = {c: i for i, c in enumerate(unique)}
    own = np.array([col[c] for c in chosen])
    text = critic.encode_text(unique)  # [C, D]
    feats = torch.stack([v["features"] for v in videos])  # [V, n, D]
    masks = torch.stack([v["mask"] for v in videos])
    # all captions x all videos, in chunks of videos: [C, V, n] -> per-time and final scores
    per_time = torch.cat([critic.score_matrix(text, feats[i:i + batch], masks[i:i + batch]).float().cpu()
                          for i in range(0, len(videos), batch)], dim=1)
    final = final_scores(per_time, masks.cpu()).numpy()  # [C, V]

    labels = np.array([v["success"] for v in videos], dtype=bool)
    tasks, groups = [v["task"] for v in videos], [v["group"] for v in videos]
    critic_scores = final[own, np.arange(len(videos))]
    motion = np.array([v["motion"] for v in videos])
    result: dict[str, Any] = {"episodes": len(videos), "successes": int(labels.sum()), "captions": len(unique),
                              "left_out_no_caption": {"failures": sum(not v["success"] for v in left_out),
                                                      "successes": sum(v["success"] for v in left_out)}}
    result["auroc"], per_task = success_auroc(critic_scores, labels, tasks)
    # retrieval R@1 (video -> caption) and monotonicity, on successes
    succ = np.flatnonzero(labels)
    hits = final[:, succ].argmax(0) == own[succ]
    result["retrieval_r1"] = float(hits.mean()) if len(succ) and len(unique) > 1 else None
    rhos = []
    for i in succ:
        n_valid = int(masks[i].sum())
        if n_valid >= 3:
            rho = spearmanr(np.arange(n_valid), per_time[own[i], i, :n_valid].numpy()).statistic
            if np.isfinite(rho):
                rhos.append(float(rho))
    result["monotonicity_spearman"] = float(np.mean(rhos)) if rhos else None
    for task, entry in per_task.items():
        t_hits = [h for h, i in zip(hits, succ, strict=True) if tasks[i] == task]
        entry["retrieval_r1"] = float(np.mean(t_hits)) if t_hits and len(unique) > 1 else None
    critic_groups = group_accuracy(critic_scores, labels, groups)
    result["group_accuracy"], result["groups"] = critic_groups["group_accuracy"], critic_groups["groups"]
    result["group_episodes"] = critic_groups["episodes"]
    result["per_task"] = per_task
    motion_auroc, motion_tasks = success_auroc(motion, labels, tasks)
    result["baselines"] = {
        "motion": {"auroc": motion_auroc, "group_accuracy": group_accuracy(motion, labels, groups)["group_accuracy"],
                   "per_task": {t: {"auroc": e["auroc"]} for t, e in motion_tasks.items()}},
        "chance": {"auroc": 0.5, "group_accuracy": critic_groups["chance"],
                   "retrieval_r1": 1 / len(unique) if len(unique) > 1 else None},
    }
    return result


def format_table(result: dict[str, Any], name: str = "VLC") -> str:
    """One markdown table: a row per metric (pooled, then AUROC per task), a column per scorer."""
    motion, chance = result["baselines"]["motion"], result["baselines"]["chance"]

    def pct(x: Any) -> str:
        return "-" if x is None else f"{100 * x:.1f}"

    rho = result["monotonicity_spearman"]
    lines = [f"| | episodes | {name} | {MOTION_NAME} | chance |", "| --- | ---: | ---: | ---: | ---: |",
             f"| AUROC, success vs failure | {result['episodes']} | {pct(result['auroc'])} | {pct(motion['auroc'])} "
             f"| {pct(chance['auroc'])} |",
             f"| group accuracy (1-of-N, {result['groups']} groups) | {result['group_episodes']} "
             f"| {pct(result['group_accuracy'])} | {pct(motion['group_accuracy'])} | {pct(chance['group_accuracy'])} |",
             f"| R@1, video to caption ({result['captions']} captions) | {result['successes']} "
             f"| {pct(result['retrieval_r1'])} | - | {pct(chance['retrieval_r1'])} |",
             f"| monotonicity (Spearman of score vs time, successes) | {result['successes']} "
             f"| {'-' if rho is None else f'{rho:.3f}'} | - | 0.000 |"]
    for task, e in result["per_task"].items():
        lines.append(f"| AUROC {task} | {e['episodes']} | {pct(e['auroc'])} | {pct(motion['per_task'][task]['auroc'])} "
                     f"| {pct(chance['auroc'])} |")
    out = result["left_out_no_caption"]
    who = f"{out['failures']} failures" + (f" and {out['successes']} successes" if out["successes"] else "")
    lines += ["", f"{who} had no caption in these shards (no success of their group or task) and were left out."]
    return "\n".join(lines)
