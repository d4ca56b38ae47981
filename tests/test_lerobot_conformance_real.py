"""The conformance corpus's v3.0 layouts read by the REAL LeRobot reader: the task it gives each frame is the
caption our ingest stores, including where the episode tables disagree with the frames' task_index (issue 25,
item 1). Runs only where the reader's venv exists (see tests/test_lerobot_real.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from lerobot_fixtures import build_v3
from test_lerobot_real import VENV, run_reader_script
from test_lerobot_wild import RED, YELLOW
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.dataset.manifest import read_manifest
from vlcdata.formats.webdataset.reader import iter_stored

pytestmark = pytest.mark.skipif(not (VENV / "bin/python").is_file(), reason=f"no real LeRobot reader venv at {VENV}")

READ = r"""
import json, sys
from ledataset.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/vlc-conformance", root=sys.argv[1])
tasks = {}
for e in range(ds.num_episodes):
    row = ds.meta.episodes[e]
    tasks[e] = sorted({ds[i]["task"] for i in range(row["dataset_from_index"], row["dataset_to_index"])})
json.dump({"num_episodes": ds.num_episodes, "tasks": tasks}, open(sys.argv[2], "w"))
"""


def _read_with_lerobot(root: Path, tmp_path: Path) -> dict:
    """What the real LeRobot reader (its own venv) says of the dataset at root."""
    run_reader_script(READ, root, tmp_path / "real.json", tmp_path)
    return json.loads((tmp_path / "real.json").read_text())


@pytest.mark.parametrize("per_file,jsonl", [(100, True), (2, False)])
def test_real_reader_and_our_ingest_give_the_same_captions(tmp_path: Path, per_file: int, jsonl: bool) -> None:
    eps = [{"length": 4 + e % 3, "task": RED if e % 2 else YELLOW, **({"meta_task": YELLOW} if e in (1, 3) else {})}
           for e in range(5)]
    root = build_v3(tmp_path / "ds", eps, per_file=per_file, episodes_jsonl=jsonl)
    real = _read_with_lerobot(root, tmp_path)
    assert real["num_episodes"] == 5
    out = tmp_path / "out"
    got = CliRunner().invoke(app, ["ingest", "lerobot", "--root", str(root), "--out", str(out), "--frames", "2",
                                   "--resolution", "16", "--workers", "0", "--quiet"])
    assert got.exit_code == 0, got.output
    m = read_manifest(out)
    ours = {ep.meta["extra"]["lerobot_episode_index"]: ep.meta["caption"]
            for s in m["shards"] for ep in iter_stored(out / s["file"])}
    assert {int(e): t for e, t in real["tasks"].items()} == {e: [c] for e, c in ours.items()}
    assert ours == {e: ep["task"] for e, ep in enumerate(eps)}
    assert m["sources"]["lerobot/ds"]["caption_disagreements"]["episodes"] == 2


@pytest.mark.parametrize("name", ["lerobot-v3.0", "lerobot-v3.0-leftover-episodes.jsonl", "lerobot-v3.0-tasks-column",
                                  "any4lerobot-two-cameras"])
def test_corpus_v3_layouts_read_alike(tmp_path: Path, name: str) -> None:
    """The corpus's v3.0 layouts are real LeRobot datasets: its reader loads them, with the tasks we caption."""
    from test_lerobot_conformance import INGESTED

    build, _, captions = INGESTED[name]
    root = build(tmp_path / name)
    real = _read_with_lerobot(root, tmp_path)
    assert {int(e): t for e, t in real["tasks"].items()} == {e: [c] for e, c in enumerate(captions)}
