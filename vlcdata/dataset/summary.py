"""Plain-text summary of a dataset manifest (printed by `vlcdata stats` and after a run)."""

from __future__ import annotations

from typing import Any


def nothing_to_contrast(captions: set[str], failures: int, what: str = "caption") -> str | None:
    """The warning for data with one caption and no failures (None otherwise): the video-language
    contrastive term compares each video with the batch's other captions and the failures, so with neither
    every loss term reaches 0 within a few steps and the critic learns nothing."""
    if len(captions) > 1 or failures:
        return None
    which = f" ({next(iter(captions))!r})" if captions else ""
    return (f"warning: one {what}{which} and no failures: the contrastive loss has nothing to contrast, so loss, "
            "CE and rank fall to 0 within a few steps and the critic learns nothing. What would help: episodes of "
            "more tasks or captions, failed episodes (kept as negatives), or mixing in another dataset")


def summary_text(manifest: dict[str, Any], max_tasks: int = 60) -> str:
    t = manifest["totals"]
    fr = manifest.get("frames", {})
    lines = [
        f"{t['episodes']} episodes ({t['successes']} successes, {t['failures']} failures), "
        f"{t['frames']} stored frames, {len(manifest['shards'])} files, storage {manifest['storage']}"
        + (f", {fr.get('stored_frames')} frames/episode at {fr.get('height')}x{fr.get('width')}" if fr else ""),
    ]
    if t.get("rejected"):
        lines.append(f"{t['rejected']} items rejected (see manifest.json 'rejected')")
    for name, info in (manifest.get("sources") or {}).items():
        lines.extend(f"note: {name}: {n}" for n in (info.get("notes") or []) if isinstance(n, str))
    for split, c in manifest["by_split"].items():
        lines.append(f"  split {split:<6} {c['episodes']:>7} episodes  {c['successes']:>7} ok  {c['failures']:>7} fail")
    tasks = manifest["by_task"]
    width = max((len(k) for k in tasks), default=4)
    lines.append(f"  {'task':<{width}}  successes  failures")
    for i, (task, c) in enumerate(tasks.items()):
        if i == max_tasks:
            lines.append(f"  ... and {len(tasks) - max_tasks} more tasks")
            break
        lines.append(f"  {task:<{width}}  {c['successes']:>9}  {c['failures']:>8}")
    if t["episodes"]:
        warning = nothing_to_contrast({k for k, c in tasks.items() if c["successes"]}, t["failures"], "task")
        lines.extend([warning] if warning else [])
    return "\n".join(lines)
