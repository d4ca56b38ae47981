"""Dataset card: DIR/README.md in the Hugging Face dataset-card format, plus a contact sheet PNG.

Written by a post-step of the dataset job (and by `vlcdata card`), from the manifest and a few stored
episodes; what differs between formats (file patterns, declared features, a sentence about the files,
how to read a few episodes) comes from the format's registry entry.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from vlcdata.core.fsutil import atomic_write_bytes, atomic_write_text
from vlcdata.formats import get_format
from vlcdata.formats.base import StoredEpisode

CARD = "README.md"
CONTACT_SHEET = "contact_sheet.png"
SHEET_EPISODES = 6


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
    header: dict[str, Any] = {
        "license": manifest["config"].get("license", "other"),
        "task_categories": ["robotics", "video-classification"],
        "tags": ["robotics", "video", "language", "reward-model", "video-language-critic",
                 *sorted({s for s in manifest["by_dataset"]})],
        "pretty_name": manifest["config"].get("name", "vlc video-caption dataset"),
        "size_categories": [_size_category(manifest["totals"]["episodes"])],
        **get_format(manifest["storage"]).card_header(manifest),
    }
    return "---\n" + yaml.safe_dump(header, sort_keys=False) + "---\n"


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
               + ", ".join(f"{s} ({c['episodes']})" for s, c in manifest["by_split"].items())
               + (f"; split rule: {manifest['config']['split_rule']}" if manifest["config"].get("split_rule") else "")
               + "\n")
    note = get_format(manifest["storage"]).card_note
    if note:
        out.append(note)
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
    episodes = list(get_format(manifest["storage"]).sample_episodes(directory, manifest, SHEET_EPISODES))
    if episodes:
        buf = io.BytesIO()
        Image.fromarray(contact_sheet(episodes)).save(buf, format="PNG")
        atomic_write_bytes(directory / CONTACT_SHEET, buf.getvalue())
    path = directory / CARD
    atomic_write_text(path, render_card(manifest, has_sheet=bool(episodes)))
    return path
