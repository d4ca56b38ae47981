"""Moved to `vlcdata.sources.toy` (a data source); this name stays until the tests that import it switch."""

from vlcdata.sources.toy import TASKS, ToySource, toy_episode, write_toy_dataset

__all__ = ["TASKS", "ToySource", "toy_episode", "write_toy_dataset"]
