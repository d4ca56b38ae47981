"""Which caption scores an episode, in one place (offline metrics, `vlcmodel score`, the trainer's validation).

Failures are stored without a caption (they are negatives in training), yet evaluation scores them with the
instruction they failed to carry out. The rule, in order:

1. the episode's own caption;
2. the caption of a captioned success of its `group` (VLMbench: captions differ per variation, so a fail case
   is judged against its own scene's instruction, not another variation's);
3. the caption of a captioned success of its `task`, in the same episodes;
4. only for `source == "metaworld"`: the task's caption in the Meta-World catalog (manifests/metaworld.json);
   other sources never borrow Meta-World captions, even for a task of the same name;
5. none: the caller leaves the episode out and says how many it left out.

"First seen wins" for 2 and 3, so the choice is deterministic in the order of the shards.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


def _catalog_caption(task: str) -> str | None:
    # imported here: the catalog module imports MuJoCo, which shards of other sources must not need
    from vlcdata.sim.metaworld import task_catalog

    entry = task_catalog()["tasks"].get(task)
    return entry["caption"] if entry else None


class ScoringCaptions:
    """Collects the captions of successes by group and task; `lookup` applies the rule above to one episode.

    Episodes are metadata mappings with `caption`, `success`, `task`, and optionally `group` and `source`
    (a stored episode's `meta`, or the dicts the evaluators build from it).
    """

    def __init__(self, episodes: Iterable[Mapping[str, Any]] = ()) -> None:
        self.by_group: dict[str, str] = {}
        self.by_task: dict[str, str] = {}
        for meta in episodes:
            self.add(meta)

    def add(self, meta: Mapping[str, Any]) -> None:
        caption = meta.get("caption")
        if not caption or not meta.get("success"):
            return
        if meta.get("group") is not None:
            self.by_group.setdefault(str(meta["group"]), caption)
        if meta.get("task"):
            self.by_task.setdefault(str(meta["task"]), caption)

    def settled(self, meta: Mapping[str, Any]) -> bool:
        """Whether more episodes can no longer change `lookup(meta)` (a streaming reader may stop)."""
        if meta.get("caption"):
            return True
        if meta.get("group") is not None:
            return str(meta["group"]) in self.by_group
        return bool(meta.get("task")) and str(meta["task"]) in self.by_task

    def lookup(self, meta: Mapping[str, Any], catalog: bool = True) -> str | None:
        """The caption that scores `meta`, or None; catalog=False stops before the Meta-World catalog."""
        if meta.get("caption"):
            return meta["caption"]
        if meta.get("group") is not None and str(meta["group"]) in self.by_group:
            return self.by_group[str(meta["group"])]
        if meta.get("task") and str(meta["task"]) in self.by_task:
            return self.by_task[str(meta["task"])]
        if catalog and meta.get("source") == "metaworld" and meta.get("task"):
            return _catalog_caption(str(meta["task"]))
        return None
