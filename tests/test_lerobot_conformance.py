"""Conformance corpus: the LeRobot layouts that LeRobot's own converters and the popular third-party ones
write, each small and generated here, each either ingested right (episode count, captions, camera, the
frames of the right episode) or refused with one line that says what to do.

Layouts, from the converters' code:
- LeRobot v2.0 (`LeRobotDataset` 0.2; `convert_dataset_v1_to_v2.py`): per-episode parquet and MP4,
  meta/episodes.jsonl, meta/tasks.jsonl, meta/stats.json.
- LeRobot v2.1 (`convert_dataset_v20_to_v21.py`): the same plus meta/episodes_stats.jsonl.
- LeRobot v3.0 (`convert_dataset_v21_to_v30.py`): episodes concatenated into data/chunk-C/file-F.parquet
  and videos/KEY/chunk-C/file-F.mp4, meta/episodes/chunk-C/file-F.parquet (with stats/* columns),
  meta/tasks.parquet with the task as the pandas index; some copies keep the v2.1 meta/episodes.jsonl.
- any4lerobot (openx2lerobot, libero2lerobot, ...): v2.1 with two cameras (observation.images.image,
  observation.images.wrist_image), `names` as {"motors": [...]}, fps 10; some write `{chunk_index}` in
  v2.1 path templates, or episodes.jsonl rows without tasks (the frames' task_index names them).
- NVIDIA GR00T (demo_data, LeRobot v2.0 "GR00T flavour"): meta/modality.json, annotation.human.* columns,
  tasks ["<instruction>", "valid"], a declared camera not shipped, float fps (tests/test_lerobot_wild.py).
- LIBERO as published on the Hub (v2.0): cameras as `image` features, PNG bytes inside the parquet.
- Per-frame next.success (LeRobot's gym_manipulator recordings): declared, episodes never true are failures.
Refused, with the fix named: LeRobot v1.x (meta_data/), an unknown codebase_version, a clone without
git-lfs, a metadata-only download, --root one directory too high.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from lerobot_fixtures import build_v2, build_v3, colour
from test_lerobot_wild import LFS_POINTER, build_groot_like
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.dataset.manifest import read_manifest
from vlcdata.formats.webdataset.reader import iter_stored

TASKS = ["pick up the red box", "open the top drawer", "put the cup on the shelf"]
EPISODES = [{"length": 5 + e, "task": TASKS[e % 3]} for e in range(4)]


def _edit_info(root: Path, **changes) -> Path:
    info = json.loads((root / "meta/info.json").read_text())
    for k, v in changes.items():
        if v is None:
            info.pop(k, None)
        else:
            info[k] = v
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


def lerobot_v20(root: Path) -> Path:
    build_v2(root, EPISODES, version="v2.0")
    (root / "meta/stats.json").write_text("{}")
    return root


def lerobot_v21(root: Path) -> Path:
    return build_v2(root, EPISODES, version="v2.1")


def lerobot_v30(root: Path) -> Path:
    return build_v3(root, EPISODES, per_file=3)  # two data files and two MP4s per camera


def lerobot_v30_with_leftover_jsonl(root: Path) -> Path:
    return build_v3(root, EPISODES, episodes_jsonl=True)


def lerobot_v30_task_column(root: Path) -> Path:
    """tasks.parquet written with the index named: the text is a `task` column."""
    import pandas as pd

    build_v3(root, EPISODES)
    names = list(dict.fromkeys(e["task"] for e in EPISODES))
    pd.DataFrame({"task_index": range(len(names))}, index=pd.Index(names, name="task")).to_parquet(
        root / "meta/tasks.parquet")
    return root


def lerobot_v30_no_episode_tasks(root: Path) -> Path:
    """An episodes parquet without the `tasks` column (hand-written v3.0 metadata): the frames name them."""
    import pyarrow.parquet as pq

    build_v3(root, EPISODES)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["tasks"]), path)
    return root


def any4lerobot_two_cameras(root: Path) -> Path:
    build_v3(root, EPISODES, cameras=("observation.images.image", "observation.images.wrist_image"))
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["action"]["names"] = {"motors": ["x", "y"]}
    info["robot_type"] = "franka"
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


def any4lerobot_chunk_index(root: Path) -> Path:
    return build_v2(root, EPISODES, data_path="data/chunk-{chunk_index:03d}/episode_{episode_index:06d}.parquet",
                    video_path="videos/chunk-{chunk_index:03d}/{video_key}/episode_{episode_index:06d}.mp4")


def any4lerobot_no_episode_tasks(root: Path) -> Path:
    return build_v2(root, EPISODES, episode_tasks=False)


def groot_v20(root: Path) -> Path:
    build_groot_like(root)
    (root / "meta/modality.json").write_text(json.dumps({"video": {"ego_view": {"original_key": "x"}}}))
    return root


def libero_images(root: Path) -> Path:
    return build_v2(root, EPISODES, version="v2.0", camera="image", camera_dtype="image")


def next_success(root: Path) -> Path:
    return build_v2(root, EPISODES, extra_features={"next.success": {"dtype": "bool", "shape": [1], "names": None}},
                    extra_columns={"next.success": lambda e, n: [e != 2 and t == n - 1 for t in range(n)]})


# (builder, camera the default picks, captions per source episode (None: a failure))
INGESTED: dict[str, tuple[Callable[[Path], Path], str, list[str | None]]] = {
    "lerobot-v2.0": (lerobot_v20, "observation.images.top", [e["task"] for e in EPISODES]),
    "lerobot-v2.1": (lerobot_v21, "observation.images.top", [e["task"] for e in EPISODES]),
    "lerobot-v3.0": (lerobot_v30, "observation.images.top", [e["task"] for e in EPISODES]),
    "lerobot-v3.0-leftover-episodes.jsonl": (lerobot_v30_with_leftover_jsonl, "observation.images.top",
                                             [e["task"] for e in EPISODES]),
    "lerobot-v3.0-tasks-column": (lerobot_v30_task_column, "observation.images.top", [e["task"] for e in EPISODES]),
    "lerobot-v3.0-no-episode-tasks": (lerobot_v30_no_episode_tasks, "observation.images.top",
                                      [e["task"] for e in EPISODES]),
    "any4lerobot-two-cameras": (any4lerobot_two_cameras, "observation.images.image", [e["task"] for e in EPISODES]),
    "any4lerobot-chunk_index": (any4lerobot_chunk_index, "observation.images.top", [e["task"] for e in EPISODES]),
    "any4lerobot-no-episode-tasks": (any4lerobot_no_episode_tasks, "observation.images.top",
                                     [e["task"] for e in EPISODES]),
    "groot-v2.0": (groot_v20, "observation.images.ego_view",
                   ["pick the pear from the counter and place it in the plate",
                    "pick the salt from the counter and place it in the plate",
                    "pick the cupcake from the counter and place it in the plate"]),
    "libero-images": (libero_images, "image", [e["task"] for e in EPISODES]),
    "next.success": (next_success, "observation.images.top", [TASKS[0], TASKS[1], None, TASKS[0]]),
}


def ingest(root: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, ["ingest", "lerobot", "--root", str(root), "--out", str(out), "--frames", "3",
                                    "--resolution", "16", "--workers", "0", "--quiet", *extra])


@pytest.mark.parametrize("name", sorted(INGESTED))
def test_layout_is_ingested_right(name: str, tmp_path: Path) -> None:
    build, camera, captions = INGESTED[name]
    root = build(tmp_path / name)
    out = tmp_path / "out"
    res = ingest(root, out)
    assert res.exit_code == 0 and "warning" not in res.output, res.output
    m = read_manifest(out)
    assert m["config"]["camera"] == camera and m["rejected"] == []
    assert m["totals"]["episodes"] == len(captions)
    assert m["totals"]["failures"] == captions.count(None)
    stored = {ep.meta["extra"]["lerobot_episode_index"]: ep for s in m["shards"] for ep in iter_stored(out / s["file"])}
    assert {i: ep.meta["caption"] for i, ep in stored.items()} == dict(enumerate(captions))
    if not name.startswith("groot"):  # frames of the right episode, first and last stored step
        for i, ep in stored.items():
            first, last = ep.frames([0, 2]).reshape(2, -1, 3).mean(1)
            n = EPISODES[i]["length"]
            assert np.abs(first - colour(i, 0)).max() < 8 and np.abs(last - colour(i, n - 1)).max() < 8, (i, first)


def _v1(root: Path) -> Path:
    (root / "meta_data").mkdir(parents=True)
    (root / "meta_data/info.json").write_text(json.dumps({"codebase_version": "v1.6", "fps": 10}))
    return root


def _unknown_version(root: Path) -> Path:
    return _edit_info(build_v2(root, EPISODES[:1]), codebase_version="v4.0")


def _no_lfs(root: Path) -> Path:
    build_v3(root, EPISODES[:2])
    for p in [*root.glob("data/*/*.parquet"), *root.glob("videos/*/*/*.mp4")]:
        p.write_text(LFS_POINTER)
    return root


def _meta_only(root: Path) -> Path:
    build_v3(root, EPISODES[:2])
    shutil.rmtree(root / "data")
    shutil.rmtree(root / "videos")
    return root


def _too_high(root: Path) -> Path:
    build_v2(root / "my_dataset", EPISODES[:1])
    return root


REFUSED: dict[str, tuple[Callable[[Path], Path], str]] = {
    "lerobot-v1.6": (_v1, "is a LeRobot v1.x dataset (meta_data/), not supported: convert it with LeRobot's "
                          "convert_dataset_v1_to_v2.py (then v2.0 -> v2.1) and ingest the result"),
    "unknown-codebase": (_unknown_version, "LeRobot codebase v4.0 is not supported (v2.x or v3.0); convert it with "
                                           "LeRobot's conversion scripts"),
    "clone-without-lfs": (_no_lfs, "data/chunk-000/file-000.parquet: this is a Git LFS pointer, not the file: run "
                                   "`git lfs pull` in"),
    "metadata-only": (_meta_only, "no data/ directory, only the metadata: the episodes' data files (e.g. "
                                  "data/chunk-000/file-000.parquet) are missing; download data/ and videos/ too"),
    "root-one-level-up": (_too_high, "one level down is a dataset: --root"),
}


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_layout_is_refused_with_what_to_do(name: str, tmp_path: Path) -> None:
    build, message = REFUSED[name]
    root = build(tmp_path / name)
    res = ingest(root, tmp_path / "out")
    assert res.exit_code == 2 and res.output.startswith("error: ") and res.output.count("\n") == 1, res.output
    assert message in res.output and "Traceback" not in res.output, res.output
    assert not (tmp_path / "out").exists()
