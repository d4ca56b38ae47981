"""Feature statistics in LeRobot's form (min, max, mean, std, count, q01..q99) for meta/stats.json.

Video statistics come from per-channel 256-bin histograms of the uint8 frames: exact, cheap, and
mergeable across episodes and work units (LeRobot itself samples frames and averages quantiles).
Image values are scaled to [0, 1] and shaped (3, 1, 1), as LeRobot does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlcdata.formats.lerobot.layout import QUANTILE_KEYS, QUANTILES


def frame_histogram(frames: np.ndarray) -> np.ndarray:
    """int64 [3, 256] counts of each channel value over T x H x W x 3 uint8 frames."""
    flat = frames.reshape(-1, 3)
    return np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)]).astype(np.int64)


def _hist_quantile(cum: np.ndarray, total: int, q: float) -> float:
    return float(np.searchsorted(cum, q * (total - 1), side="right"))


def histogram_stats(hist: np.ndarray, num_frames: int) -> dict[str, Any]:
    """LeRobot video stats from [3, 256] counts; values in [0, 1], shape (3, 1, 1); count = frames."""
    hist = np.asarray(hist, dtype=np.float64)
    values = np.arange(256, dtype=np.float64) / 255.0
    out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *QUANTILE_KEYS)}
    for c in range(3):
        h = hist[c]
        total = h.sum()
        nz = np.nonzero(h)[0]
        mean = float((h * values).sum() / total)
        out["min"].append(float(values[nz[0]]))
        out["max"].append(float(values[nz[-1]]))
        out["mean"].append(mean)
        out["std"].append(float(np.sqrt(max((h * (values - mean) ** 2).sum() / total, 0.0))))
        cum = np.cumsum(h)
        for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
            out[key].append(_hist_quantile(cum, int(total), q) / 255.0)
    stats: dict[str, Any] = {k: [[[v]] for v in vals] for k, vals in out.items()}
    stats["count"] = [int(num_frames)]
    return stats


def array_stats(values: np.ndarray) -> dict[str, Any]:
    """LeRobot stats of a per-frame feature: a scalar (shape [1]) or [n, D] rows (one value per dimension)."""
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(len(v), -1) if v.ndim > 1 else v.reshape(-1, 1)
    stats = {"min": v.min(axis=0).tolist(), "max": v.max(axis=0).tolist(), "mean": v.mean(axis=0).tolist(),
             "std": v.std(axis=0).tolist(), "count": [int(len(v))]}
    for key, q in zip(QUANTILE_KEYS, np.quantile(v, QUANTILES, axis=0), strict=True):
        stats[key] = q.tolist()
    return stats
