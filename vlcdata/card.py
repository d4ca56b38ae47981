"""Dataset card: DIR/README.md in the Hugging Face dataset-card format, plus a contact sheet PNG."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from vlcdata.fsutil import atomic_write_bytes, atomic_write_text
from vlcdata.readers import StoredEpisode, iter_stored
from vlcdata.sinks.webdataset import frame_member

CARD = "README.md"
CONTACT_SHEET = "contact_sheet.png"
SHEET_EPISODES = 6


def _sample_episodes(directory: Path, manifest: dict[str, Any], n: int) -> Iterator[StoredEpisode]:
    """A few episodes, successes and failures alike, from the first files of each split."""
    if manifest["storage"] == "lerobot":
        from vlcdata.lerobot.reader import iter_stored_lerobot

        yield from iter_stored_lerobot(directory, limit=n)
        return
    taken = 0
    for shard in manifest["shards"]:
        for ep in iter_stored(directory / shard["file"]):
            yield ep
            taken += 1
            if taken >= n:
                return
            break  # one per shard: spread over tasks/units


def contact_sheet(episodes: list[StoredEpisode], thumb: int = 112) -> np.ndarray:
    """Rows of (first, middle, last) frames, one row per episode, labelled with its task and outcome."""
    from PIL import ImageDraw

    rows = []
    for ep in episodes:
        frames = ep.frames([0, ep.num_frames // 2, ep.num_frames - 1])
        row = Image.fromarray(np.concatenate([np.asarray(Image.fromarray(f).resize((thumb, thumb))) for f in frames],
                                             axis=1))
        label = f"{ep.meta.get('task', '')} - {'success' if ep.meta.get('success') else 'failure'}"
        draw = ImageDraw.Draw(row)
        box = draw.textbbox((3, 3), label)
        draw.rectangle((box[0] - 2, box[1] - 2, box[2] + 2, box[3] + 2), fill=(0, 0, 0))
        draw.text((3, 3), label, fill=(255, 255, 255))
        rows.append(np.asarray(row))
    return np.concatenate(rows, axis=0)


def _yaml_header(manifest: dict[str, Any]) -> str:
    splits = sorted(manifest["by_split"])
    pattern = "{split}-*.tar" if manifest["storage"] == "webdataset" else "data/*/*.parquet"
    header: dict[str, Any] = {
        "license": manifest["config"].get("license", "other"),
        "task_categories": ["robotics", "video-classification"],
        "tags": ["robotics", "video", "language", "reward-model", "video-language-critic",
                 *sorted({s for s in manifest["by_dataset"]})],
        "pretty_name": manifest["config"].get("name", "vlc video-caption dataset"),
        "size_categories": [_size_category(manifest["totals"]["episodes"])],
    }
    if manifest["storage"] == "webdataset":
        header["configs"] = [{"config_name": "default",
                              "data_files": [{"split": s, "path": pattern.format(split=s)} for s in splits]}]
        header["dataset_info"] = {"features": _webdataset_features(manifest)}
    else:
        header["configs"] = [{"config_name": "default", "data_files": pattern}]
    return "---\n" + yaml.safe_dump(header, sort_keys=False) + "---\n"


# Declared so `datasets.load_dataset(DIR)` does not infer types from the first sample (a failure's null caption
# would otherwise fix the column type to null). `extra` varies by source and stays in the raw KEY.json only.
_META_FEATURES: list[dict[str, Any]] = [
    {"name": "key", "dtype": "string"}, {"name": "source", "dtype": "string"},
    {"name": "dataset", "dtype": "string"}, {"name": "split", "dtype": "string"},
    {"name": "caption", "dtype": "string"}, {"name": "success", "dtype": "bool"},
    {"name": "task", "dtype": "string"}, {"name": "frame_steps", "sequence": "int64"},
    {"name": "num_steps", "dtype": "int64"}, {"name": "fps", "dtype": "float64"},
    {"name": "embodiment", "dtype": "string"}, {"name": "camera", "dtype": "string"},
    {"name": "group", "dtype": "string"}, {"name": "num_frames", "dtype": "int64"},
    {"name": "height", "dtype": "int64"}, {"name": "width", "dtype": "int64"},
]


def _webdataset_features(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    k = int(manifest.get("frames", {}).get("stored_frames") or 0)
    return [{"name": "json", "struct": _META_FEATURES},
            *[{"name": frame_member("", i).lstrip("."), "dtype": "image"} for i in range(k)]]


def _size_category(n: int) -> str:
    for limit, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")):
        if n < limit:
            return name
    return "1M<n<10M"


def render_card(manifest: dict[str, Any], has_sheet: bool) -> str:
    t, fr = manifest["totals"], manifest.get("frames", {})
    out = [_yaml_header(manifest), f"# {manifest['config'].get('name', 'Video-caption dataset')}\n"]
    out.append(
        "Video-caption episodes for training a Video-Language Critic (a language-conditioned reward model). "
        "Successes carry their instruction as caption; failures carry none and serve only as negatives.\n"
    )
    out.append("## Contents\n")
    out.append(f"- {t['episodes']} episodes: {t['successes']} successes, {t['failures']} failures; "
               f"{t['frames']} stored frames; {t.get('rejected', 0)} source items rejected")
    if fr:
        out.append(f"- {fr.get('stored_frames')} stored frames per episode (uniform over the episode, first and "
                   f"last kept; `frame_steps` in each sample's JSON gives the original step), "
                   f"{fr.get('height')}x{fr.get('width')} RGB")
    out.append(f"- storage: {manifest['storage']}; splits: "
               + ", ".join(f"{s} ({c['episodes']})" for s, c in manifest["by_split"].items()) + "\n")
    if manifest["storage"] == "webdataset":
        out.append("Each sample of a `{split}-NNNNNN.tar` shard is `KEY.json` (caption, success, task, frame_steps) "
                   "plus `KEY.f000.jpg` ... one JPEG per stored frame.\n")
    out.append("## Episodes per task\n")
    splits = sorted(manifest["by_split"])
    head = "| task | " + " | ".join(f"{s} successes | {s} failures" for s in splits) + " |"
    out.append(head)
    out.append("|" + "---|" * (1 + 2 * len(splits)))
    for task in manifest["by_task"]:
        cells = []
        for s in splits:
            c = manifest["by_split_task"].get(s, {}).get(task, {"successes": 0, "failures": 0})
            cells += [str(c["successes"]), str(c["failures"])]
        out.append(f"| {task} | " + " | ".join(cells) + " |")
    out.append("")
    if has_sheet:
        out.append("## Sample frames\n")
        out.append(f"First, middle and last stored frame of a few episodes:\n\n![contact sheet]({CONTACT_SHEET})\n")
    out.append("## How it was made\n")
    out.append(f"```\n{manifest['command']}\n```\n")
    out.append("Configuration (the dataset's fingerprint; seeds included):\n")
    out.append("```yaml\n" + yaml.safe_dump(manifest["config"], sort_keys=True) + "```\n")
    out.append("Package versions: " + ", ".join(f"{k} {v}" for k, v in manifest["versions"].items()) + "\n")
    if manifest.get("sources"):
        out.append("## Sources and citations\n")
        for name, info in manifest["sources"].items():
            out.append(f"### {name}\n")
            if name in manifest["by_dataset"]:
                c = manifest["by_dataset"][name]
                out.append(f"- stored: {c['episodes']} episodes, {c['frames']} frames; skipped: {c.get('rejected', 0)}")
            for k, v in info.items():
                if k != "citation":
                    out.append(f"- {k}: {v}")
            if info.get("citation"):
                out.append(f"\n```bibtex\n{info['citation'].strip()}\n```\n")
    return "\n".join(out) + "\n"


def write_card(directory: Path, manifest: dict[str, Any]) -> Path:
    directory = Path(directory)
    episodes = list(_sample_episodes(directory, manifest, SHEET_EPISODES))
    if episodes:
        import io

        buf = io.BytesIO()
        Image.fromarray(contact_sheet(episodes)).save(buf, format="PNG")
        atomic_write_bytes(directory / CONTACT_SHEET, buf.getvalue())
    path = directory / CARD
    atomic_write_text(path, render_card(manifest, has_sheet=bool(episodes)))
    return path
