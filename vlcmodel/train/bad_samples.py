"""Bad training samples (undecodable frame, broken KEY.json, frames of mixed sizes): skipped, counted, and the
run stopped past `--max-bad`, as the data commands do with bad items.

The stream drops a bad item from its batch but counts it as consumed (`vlcmodel.data.streams.BatchStream.reject`),
so a resumed run composes the same batches; the counts travel in trainer_state.json, so they resume too.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from vlcdata.core.errors import DataError

JUDGED_FROM = 100  # samples read before the fraction is judged (one bad sample in the first batch is no trend)


@dataclass
class BadSamples:
    max_bad: float
    bad: int = 0
    read: int = 0
    first: str | None = None

    @classmethod
    def from_state(cls, saved: dict[str, Any] | None, max_bad: float) -> BadSamples:
        saved = saved or {}
        return cls(max_bad, int(saved.get("bad", 0)), int(saved.get("read", 0)), saved.get("first"))

    def state(self) -> dict[str, Any]:
        return {"bad": self.bad, "read": self.read, "first": self.first}

    def metrics(self) -> dict[str, int]:
        return {"bad_samples": self.bad} if self.bad else {}

    def add(self, reasons: list[str], read: int, final: bool = False) -> None:
        """Count one batch's skipped items; DataError (one line, naming the first) past the threshold."""
        if reasons and self.first is None:
            self.first = reasons[0]
            print(f"warning: skipped a bad sample ({reasons[0]}); bad samples are counted against --max-bad "
                  f"{self.max_bad:g}", file=sys.stderr)
        self.bad += len(reasons)
        self.read += read
        if self.bad and (self.read >= JUDGED_FROM or final) and self.bad > self.max_bad * self.read:
            raise DataError(f"{self.bad} of {self.read} samples were bad (> --max-bad {self.max_bad:g}); the first: "
                            f"{self.first}")


def next_batch(it: Iterator[dict[str, Any]]) -> dict[str, Any]:
    """The next batch; a DataError a DataLoader worker raised comes back as its own one line (torch re-raises it
    with the worker's traceback in the message)."""
    try:
        return next(it)
    except DataError as exc:
        text = str(exc).strip()
        if "Traceback" in text:
            text = text.splitlines()[-1].split("DataError: ", 1)[-1]
        raise DataError(text) from None
