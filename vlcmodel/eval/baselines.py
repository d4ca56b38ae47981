"""Scores to set a critic against: a non-learned motion rule, chance, and the paper's reported numbers.

The motion rule — "the video whose last frame differs most from its first" — needs no caption and no
training. On 1-of-6 Meta-World groups it beats chance by far (successful runs move things; stalled runs
don't), so a critic that does not beat it has not learned what success looks like. It is computed on the
very frames the critic is given: the 12 sampled frames, resized and cropped to the critic's input size,
as uint8 RGB before normalisation.
"""

from __future__ import annotations

from typing import Any

import numpy as np

MOTION_NAME = "motion (last vs first frame)"
PAPER_SOURCE = "reported by the paper (Table 'Model-based experiment', 50 inits per task), not measured here"

# The paper's Table "Model-based experiment" (accuracy %, 1 success vs 5 wrong-target runs, MW10 held-out
# tasks), keyed by our rank columns (task, mode). Its "Mean" column is printed as reported: VLC's per-task
# values average 81.9, the paper prints 80.
PAPER_MODEL_BASED: dict[str, dict[str, Any]] = {
    "VLC": {"mean": 80, "cells": {
        ("plate-slide-side-v3", "both"): 100, ("stick-push-v3", "both"): 20, ("handle-pull-side-v3", "both"): 96,
        ("faucet-open-v3", "both"): 100, ("door-open-v3", "both"): 40, ("coffee-push-v3", "both"): 94,
        ("button-press-topdown-wall-v3", "both"): 54, ("reach-v3", "both"): 82,
        ("pick-out-of-hole-v3", "object"): 100, ("pick-out-of-hole-v3", "goal"): 100,
        ("assembly-v3", "object"): 97, ("assembly-v3", "goal"): 100}},
    "RoboCLIP": {"mean": 46, "cells": {
        ("plate-slide-side-v3", "both"): 88, ("stick-push-v3", "both"): 60, ("handle-pull-side-v3", "both"): 58,
        ("faucet-open-v3", "both"): 4, ("door-open-v3", "both"): 86, ("coffee-push-v3", "both"): 32,
        ("button-press-topdown-wall-v3", "both"): 4, ("reach-v3", "both"): 14,
        ("pick-out-of-hole-v3", "object"): 26, ("pick-out-of-hole-v3", "goal"): 82,
        ("assembly-v3", "object"): 44, ("assembly-v3", "goal"): 50}},
    "LOReL": {"mean": 36, "cells": {
        ("plate-slide-side-v3", "both"): 26, ("stick-push-v3", "both"): 14, ("handle-pull-side-v3", "both"): 44,
        ("faucet-open-v3", "both"): 14, ("door-open-v3", "both"): 4, ("coffee-push-v3", "both"): 22,
        ("button-press-topdown-wall-v3", "both"): 22, ("reach-v3", "both"): 28,
        ("pick-out-of-hole-v3", "object"): 72, ("pick-out-of-hole-v3", "goal"): 54,
        ("assembly-v3", "object"): 100, ("assembly-v3", "goal"): 30}},
}


def motion_score(frames: np.ndarray, mask: np.ndarray | None = None) -> float:
    """uint8 [T, H, W, 3] sampled frames (+ validity mask) -> mean |last valid frame - first frame|, in 0..255."""
    last = int(np.flatnonzero(mask)[-1]) if mask is not None else len(frames) - 1
    return float(np.abs(frames[last].astype(np.int16) - frames[0].astype(np.int16)).mean())


def paper_rows(columns: list[tuple[str, str, str]]) -> dict[str, Any] | None:
    """The paper's rows for the (task, mode, label) columns shown, or None when it has none of them.

    Values are fractions like our rows. The mean is the paper's own when every one of its columns is shown,
    else the mean of its cells over the columns shown (comparable with our mean over the same columns).
    """
    keys = [(task, mode) for task, mode, _ in columns]
    if not any(k in PAPER_MODEL_BASED["VLC"]["cells"] for k in keys):
        return None
    rows = []
    for name, entry in PAPER_MODEL_BASED.items():
        cells = {label: (entry["cells"][k] / 100 if k in entry["cells"] else None)
                 for k, (_, _, label) in zip(keys, columns, strict=True)}
        shown = [v for v in cells.values() if v is not None]
        full = set(entry["cells"]) <= set(keys)
        rows.append({"name": name, "accuracy": cells,
                     "mean": entry["mean"] / 100 if full else float(np.mean(shown)),
                     "mean_is_reported": full})
    return {"source": PAPER_SOURCE, "rows": rows}
