"""`OUT/{reward}/seed{k}/metrics.jsonl`: SAC losses, Q values, alpha and steps/s as the run goes.

One JSON line every `log_every` environment steps once updates have started (CleanRL logs the same
quantities every 100 steps). The values are read from the agent's device tensors of the latest update
(`SACAgent.last_stats`) only here, so the update itself never waits for the host. A resumed run first
drops the lines after its checkpoint, so the file reads like one uninterrupted run (steps/s aside).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from vlcdata.core.fsutil import atomic_write_text

METRICS_FILE = "metrics.jsonl"


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The rows of a metrics file; a torn last line (a run killed mid-write) is left out."""
    if not Path(path).is_file():
        return []
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


class MetricsLog:
    """Appends one row per `write`; opened at `start_step`, it keeps only the rows up to that step."""

    def __init__(self, path: Path, start_step: int) -> None:
        self.path = Path(path)
        kept = [r for r in read_metrics(self.path) if r["step"] <= start_step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        self._last_step, self._last_time = start_step, time.perf_counter()

    def write(self, step: int, stats: dict[str, Any], **extra: Any) -> dict[str, Any]:
        """Log the agent's latest update stats (tensors: one host sync here) at environment step `step`."""
        import torch

        now = time.perf_counter()
        names = sorted(stats)
        parts = [stats[n].detach().float().reshape(-1) for n in names]
        values = torch.cat(parts).cpu().tolist() if parts else []  # the one transfer to the host
        row: dict[str, Any] = {"step": step}
        for name, part in zip(names, parts, strict=True):
            row[name], values = (values[0] if part.numel() == 1 else values[:part.numel()]), values[part.numel():]
        row.update(extra)
        row["steps_per_s"] = round((step - self._last_step) / max(now - self._last_time, 1e-9), 2)
        self._last_step, self._last_time = step, now
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        return row
