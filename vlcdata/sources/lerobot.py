"""Existing LeRobot datasets (v2.0/v2.1/v3.0, local root or Hugging Face Hub) as a source of Episodes.

Each episode: its instruction (the first task string that reads as one) is the caption; it is a failure
(no caption, kept as a negative) only where the dataset says so (`vlcdata.formats.lerobot.reader`:
per-episode success fields, per-frame `next.success`, or this project's own flags when re-ingesting our
LeRobot output). Only the K stored frames (`storage_indices`) of the chosen camera are decoded, then
resized to RESOLUTION x RESOLUTION; `action` and `observation.state`, where the dataset has them, are kept
for those frames (the action taken at that frame, as LeRobot records it). A work unit is a range of
episodes (`episodes_per_unit`), so an interrupted run resumes per range.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from vlcdata.core.episode import Episode, make_key
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.frames import to_square
from vlcdata.core.sampling import storage_indices
from vlcdata.core.splits import hash_split
from vlcdata.formats.lerobot import layout as fmt
from vlcdata.formats.lerobot.cameras import choose_camera
from vlcdata.formats.lerobot.metadata import read_info
from vlcdata.formats.lerobot.reader import LeRobotEpisodes
from vlcdata.pipeline.units import UnitWriter, WorkUnit, file_signature

SOURCE_INFO_BASE = {
    "citation": """@misc{cadene2024lerobot,
  author = {Cadene, Remi and Alibert, Simon and Soare, Alexander and Gallouedec, Quentin and Zouitine, Adil
            and Palma, Steven and Kooijmans, Pepijn and Aractingi, Michel and Shukor, Mustafa and Aubakirova, Dana
            and Russi, Martino and Capuano, Francesco and Pascal, Caroline and Choghari, Jade and Moss, Jess
            and Wolf, Thomas},
  title = {LeRobot: State-of-the-art Machine Learning for Real-World Robotics in Pytorch},
  howpublished = {https://github.com/huggingface/lerobot},
  year = {2024}
}""",
}


def _snapshot(repo_id: str, revision: str | None, cache_dir: Path | None, patterns: list[str]) -> Path:
    from huggingface_hub import snapshot_download

    kwargs: dict[str, Any] = {"repo_id": repo_id, "repo_type": "dataset", "revision": revision,
                              "cache_dir": str(cache_dir) if cache_dir else None, "allow_patterns": patterns}
    try:
        return Path(snapshot_download(**kwargs))
    except Exception as exc:  # noqa: BLE001 - network, auth, offline mode, missing repo: one line for the user
        try:
            return Path(snapshot_download(**kwargs, local_files_only=True))
        except Exception:  # noqa: BLE001
            pass
        raise UserError(f"cannot download {repo_id} from the Hugging Face Hub ({type(exc).__name__}); "
                        "check the network and the repo id, or pass --root with a local copy") from None


def download(repo_id: str, revision: str | None = None, cache_dir: Path | None = None,
             camera: str | None = None) -> Path:
    """A local snapshot of a Hub dataset with only the chosen camera's videos (the cached copy when offline).

    First the metadata (to pick the camera), then the data files and that camera's videos (v3.0:
    videos/KEY/..., v2.x: videos/chunk-C/KEY/...). UserError when the Hub cannot be reached.
    """
    root = _snapshot(repo_id, revision, cache_dir, ["meta/*", "README.md"])
    if not (root / fmt.INFO).is_file():
        raise UserError(f"{repo_id} on the Hugging Face Hub has no {fmt.INFO}: not a LeRobot dataset")
    cam = choose_camera(read_info(root), camera, repo_id, None if camera else _hub_has_videos(repo_id, revision))
    return _snapshot(repo_id, revision, cache_dir, ["meta/*", "README.md", "data/*", f"videos/{cam}/*",
                                                    f"videos/*/{cam}/*"])


def _hub_has_videos(repo_id: str, revision: str | None) -> Any:
    """`has_files` for choosing the default camera on the Hub: whether the repo lists videos of it (None when
    the listing is unavailable, e.g. offline: the declared order decides)."""
    try:
        from huggingface_hub import HfApi

        files = HfApi().list_repo_files(repo_id, repo_type="dataset", revision=revision)
    except Exception:  # noqa: BLE001 - offline, auth, rate limits: fall back to the declared order
        return None
    dirs = {part for f in files if f.startswith("videos/") for part in f.split("/")[1:-1]}
    return lambda cam: cam in dirs


def resize(frames: np.ndarray, res: int, aspect: str) -> np.ndarray:
    """T x H x W x 3 -> T x res x res x 3 (`vlcdata.frames.to_square`: crop or pad)."""
    if frames.shape[1:3] == (res, res):
        return frames
    return np.stack([to_square(Image.fromarray(f), res, aspect) for f in frames])


_OPEN: dict[tuple[str, str | None, str, str], LeRobotEpisodes] = {}


def _episodes(p: dict[str, Any]) -> LeRobotEpisodes:
    info = Path(p["root"]) / fmt.INFO
    key = (p["root"], p["camera"], p["name"], str(file_signature(info)))  # a changed dataset is opened afresh
    if key not in _OPEN:
        _OPEN.clear()
        # a unit's worker needs no dataset-wide label check (the command ran it): episodes are read lazily
        _OPEN[key] = LeRobotEpisodes(Path(p["root"]), camera=p["camera"], name=p["name"], check=False)
    return _OPEN[key]


def episode_at(eps: LeRobotEpisodes, i: int, p: dict[str, Any]) -> Episode:
    """Episode i with K stored frames decoded (only those) and resized."""
    meta = eps.meta(i)
    n = eps.length(i)
    positions = storage_indices(n, p["frames"])
    unique, inverse = np.unique(positions, return_inverse=True)
    # each frame resized as it is decoded (one full-size frame held at a time); short episodes repeat steps:
    # decode each once
    frames = eps.frames(i, unique, transform=lambda f: resize(f[None], p["resolution"], p["aspect"])[0])[inverse]
    if not frames.any():  # `vlcdata validate` fails a dataset holding an all-black episode: never store one
        others = eps.cameras_with_content(i, unique)
        raise DataError(f"camera {eps.camera} is all black in the {len(unique)} frames read (validate rejects "
                        "all-black episodes); " + (f"cameras with content in this episode: {', '.join(others)} "
                                                   "(choose one with --camera)" if others else
                                                   "no other camera of this episode has content"))
    steps = [meta["frame_steps"][int(j)] for j in positions]
    vectors = eps.vectors(i, positions)  # action / state at the stored steps, where the dataset has them
    if eps.ours:  # our own output: keep its records as they are
        split, key = meta["split"], meta["key"]
    else:
        split = hash_split(make_key("lerobot", eps.name, meta["split"], f"{i:06d}"), p["val_fraction"],
                           meta["split"])
        key = make_key("lerobot", eps.name, split, f"{i:06d}")
    if meta["success"] and meta["caption"] is None:
        raise DataError("successful episode without a task string")
    return Episode(
        key=key, source=meta["source"], dataset=meta["dataset"], split=split, caption=meta["caption"],
        success=meta["success"], task=meta["task"], frames=frames, frame_steps=steps, num_steps=meta["num_steps"],
        fps=meta["fps"], embodiment=meta["embodiment"], camera=meta["camera"], group=meta["group"],
        extra={**meta["extra"], "lerobot_episode_index": i} if not eps.ours else meta["extra"],
        action=vectors.get("action"), state=vectors.get("state"),
    )


@dataclass(frozen=True)
class LeRobotSource:
    """Ranges of `per_unit` episodes of the first `num_episodes`; `payload` (root, camera, name, frames,
    resolution, aspect, val_fraction) goes into every unit."""

    num_episodes: int
    per_unit: int
    payload: dict[str, Any]
    name: str = "lerobot"

    def plan(self) -> list[WorkUnit]:
        n, per = self.num_episodes, self.per_unit
        return [WorkUnit(u, f"episodes-{start:06d}-{min(start + per, n):06d}",
                         {**self.payload, "start": start, "stop": min(start + per, n)})
                for u, start in enumerate(range(0, n, per))]

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        p = unit.payload
        eps = _episodes(p)
        for i in range(p["start"], p["stop"]):
            try:
                episode = episode_at(eps, i, p)
            except (DataError, ValueError) as exc:  # a rerun retries it once one of its files changes
                writer.reject(f"episode {i}", str(exc), watch=eps.episode_files(i))
                continue
            except (KeyError, TypeError, IndexError) as exc:  # a malformed metadata row: a rerun would repeat it
                writer.reject(f"episode {i}", f"malformed episode metadata ({type(exc).__name__}: {exc})")
                continue
            writer.add(episode)


def source_info(eps: LeRobotEpisodes, origin: str) -> dict[str, Any]:
    """The manifest's (and card's) entry for the source: where it came from, and what the reader decided
    about its labels (`notes`; captions that disagree with the episode tables, the first few listed)."""
    info = {**SOURCE_INFO_BASE, "origin": origin, "codebase_version": eps.version,
            "license": eps.info.get("license", "see the source dataset"), "robot_type": eps.info.get("robot_type")}
    if eps.notes:
        info["notes"] = list(eps.notes)
    if eps.disagreements:
        info["caption_disagreements"] = {"episodes": len(eps.disagreements), "caption_from": "per-frame task_index",
                                         "first": eps.disagreements[:5]}
    return info


def warning_lines(eps: LeRobotEpisodes) -> list[str]:
    """What the user is told before the run: one `warning:` line per note."""
    return [f"warning: {eps.name}: {note}" for note in eps.notes]
