"""VLMbench (RLBench-layout) episode folders: `source` (layout, episodes, the Source) and `safe_pickle`
(the restricted unpickler that reads low_dim_obs.pkl without RLBench and without running code)."""

from vlcdata.sources.vlmbench.source import (
    CAMERAS,
    CITATION,
    SOURCE,
    VLMbenchSource,
    discover_units,
    episode_dirs,
    layout_split,
    read_episode,
)

__all__ = ["CAMERAS", "CITATION", "SOURCE", "VLMbenchSource", "discover_units", "episode_dirs", "layout_split",
           "read_episode"]
