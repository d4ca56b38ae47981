"""A check on what training actually sees: one caption and no failures leave nothing to contrast.

Most single-task datasets are like this: every video matches every caption in its batch, there is no
failure to rank below a success, and loss, CE and rank all reach 0 within ~20 steps while the critic learns
nothing. `ContrastCheck` watches the first batches (whatever the stream: shards, LeRobot, features) and
returns the warning once (`vlcdata.dataset.summary.nothing_to_contrast`, the line `vlcdata stats` prints).
"""

from __future__ import annotations

from typing import Any

from vlcdata.dataset.summary import nothing_to_contrast

WINDOW = 20  # batches: by then a collapsed run's losses are already 0


class ContrastCheck:
    def __init__(self, window: int = WINDOW) -> None:
        self.window = window
        self.captions: set[str] = set()
        self.failures = 0
        self.batches = 0
        self.done = False

    def update(self, batch: dict[str, Any], last: bool = False) -> str | None:
        """Count one batch; the warning when the window (or the run, `last`) ends with nothing to contrast."""
        if self.done:
            return None
        self.batches += 1
        success = [bool(s) for s in batch["success"].tolist()] if hasattr(batch["success"], "tolist") \
            else [bool(s) for s in batch["success"]]
        self.failures += sum(1 for s in success if not s)
        self.captions.update(c for c, s in zip(batch["caption"], success, strict=False) if c and s)
        if len(self.captions) > 1 or self.failures:
            self.done = True
            return None
        if self.batches >= self.window or last:
            self.done = True
            warning = nothing_to_contrast(self.captions, self.failures)
            return f"{warning} (seen in the first {self.batches} batches)" if warning else None
        return None
