"""What the report shows of a critic's scores: per-caption rankings and the worst mistakes. Pure functions
of `{key: {caption, scores}}` and the episodes' success labels; an episode's score is its last prefix score
S(v_1:T, c), the one offline evaluation ranks by."""

from __future__ import annotations

from collections import defaultdict
from typing import Any


def final(entry: dict[str, Any]) -> float:
    return float(entry["scores"][-1])


def worst_drop(scores: list[float]) -> tuple[float, int]:
    """The largest fall of the score below its running maximum, and the index where it bottoms out."""
    best, drop, at = float("-inf"), 0.0, 0
    for i, v in enumerate(scores):
        best = max(best, v)
        if best - v > drop:
            drop, at = best - v, i
    return drop, at


def rankings(scores: dict[str, dict[str, Any]], success: dict[str, bool]) -> list[dict[str, Any]]:
    """Per caption: its episodes by descending final score, and the fraction of (success, failure) pairs
    ordered correctly (the per-caption AUROC; None without both). Captions in order of that fraction, worst
    first, so the page opens on what the critic gets wrong."""
    by: dict[str, list[str]] = defaultdict(list)
    for key, entry in scores.items():
        by[entry["caption"]].append(key)
    out = []
    for caption, keys in by.items():
        keys = sorted(keys, key=lambda k: (-final(scores[k]), k))
        pos = [final(scores[k]) for k in keys if success[k]]
        neg = [final(scores[k]) for k in keys if not success[k]]
        pairs = len(pos) * len(neg)
        right = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)
        out.append({"caption": caption, "keys": keys, "successes": len(pos), "failures": len(neg),
                    "pair_accuracy": right / pairs if pairs else None})
    return sorted(out, key=lambda r: (r["pair_accuracy"] if r["pair_accuracy"] is not None else 2.0,
                                      r["caption"]))


def mistakes(scores: dict[str, dict[str, Any]], success: dict[str, bool],
             top: int = 20) -> dict[str, list[dict[str, Any]]]:
    """`outscoring`: failures whose final score beats the lowest success of the same caption, by margin;
    `drops`: successes whose score falls below its running maximum, by the size of the fall. `top` each."""
    low: dict[str, tuple[float, str]] = {}
    for key, entry in scores.items():
        if success[key] and (entry["caption"] not in low or final(entry) < low[entry["caption"]][0]):
            low[entry["caption"]] = (final(entry), key)
    outscoring = []
    for key, entry in scores.items():
        if not success[key] and entry["caption"] in low and final(entry) > low[entry["caption"]][0]:
            beaten = [k for k, e in scores.items() if success[k] and e["caption"] == entry["caption"]
                      and final(e) < final(entry)]
            outscoring.append({"key": key, "versus": low[entry["caption"]][1], "caption": entry["caption"],
                               "margin": final(entry) - low[entry["caption"]][0], "beaten": len(beaten)})
    drops = []
    for key, entry in scores.items():
        drop, at = worst_drop(entry["scores"])
        if success[key] and drop > 0:
            drops.append({"key": key, "caption": entry["caption"], "drop": drop, "at": at})
    return {"outscoring": sorted(outscoring, key=lambda m: (-m["margin"], m["key"]))[:top],
            "drops": sorted(drops, key=lambda m: (-m["drop"], m["key"]))[:top]}
