"""Moved to `vlcdata.core.sampling`; this name stays until the modules outside vlcdata that import it switch."""

from vlcdata.core.sampling import (
    DEFAULT_STORED_FRAMES,
    NUM_FRAMES,
    eval_indices,
    history_indices,
    storage_indices,
    train_indices,
)

__all__ = ["DEFAULT_STORED_FRAMES", "NUM_FRAMES", "eval_indices", "history_indices", "storage_indices",
           "train_indices"]
