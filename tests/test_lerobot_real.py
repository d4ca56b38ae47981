"""Our LeRobot v3.0 output read by the REAL LeRobot reader (`lerobot-dataset` 0.4.4) and lerobot-doctor.

The reader cannot live in this project's environment (lerobot pins torch < 2.11), so it runs in a venv of
its own, built by `bash ../shared/tools/lerobot-reader-venv.sh /tmp/lrenv/venv` (`.ci/run` builds one and
sets VLC_LEROBOT_VENV to it; set it yourself for another location). Without that venv the tests are skipped.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_lerobot import NUM_FRAMES, SIZE, expected_episodes, write_toy

VENV = Path(os.environ.get("VLC_LEROBOT_VENV", "/tmp/lrenv/venv"))
pytestmark = [
    pytest.mark.skipif(not (VENV / "bin/python").is_file(),
                       reason=f"no real LeRobot reader venv at {VENV} (build: bash "
                              "../shared/tools/lerobot-reader-venv.sh VENV; or set VLC_LEROBOT_VENV)"),
]

READ = r"""
import json, sys
import numpy as np
from ledataset.datasets.lerobot_dataset import LeRobotDataset
root, out = sys.argv[1], sys.argv[2]
ds = LeRobotDataset("local/vlc-test", root=root)
key = ds.meta.video_keys[0]
eps = []
frames = []
for e in range(ds.num_episodes):
    row = ds.meta.episodes[e]
    items = [ds[i] for i in range(row["dataset_from_index"], row["dataset_to_index"])]
    eps.append({"episode_index": e, "tasks": list(row["tasks"]), "task": [it["task"] for it in items],
                "frame_index": [int(it["frame_index"]) for it in items],
                "episode_of_items": [int(it["episode_index"]) for it in items],
                "frame_step": [int(it["frame_step"]) for it in items],
                "action": [it["action"].tolist() for it in items],
                "state": [it["observation.state"].tolist() for it in items],
                "success": [bool(it["success"]) for it in items], "key": row["vlc/key"]})
    frames.append(np.stack([(it[key].numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0) for it in items]))
np.save(out + ".npy", np.stack(frames))
json.dump({"num_episodes": ds.num_episodes, "num_frames": ds.num_frames, "fps": ds.fps,
           "video_keys": ds.meta.video_keys, "episodes": eps}, open(out + ".json", "w"))
"""


def _env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": "", "HF_DATASETS_CACHE": os.environ.get(
        "HF_DATASETS_CACHE", "/tmp/vlc-hf-datasets-cache")}


def run_reader_script(code: str, root: Path, out: Path, tmp_path: Path) -> None:
    """Run `code` (argv: root, out) in the real LeRobot reader's own venv; it must exit 0."""
    script = tmp_path / "read.py"
    script.write_text(code)
    res = subprocess.run([str(VENV / "bin/python"), str(script), str(root), str(out)],
                         capture_output=True, text=True, env=_env(), timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]


def _read_with_real_reader(root: Path, tmp_path: Path) -> dict:
    """Run the real LeRobot reader (its own venv) on `root`; its summary JSON (frames in tmp_path/real.npy)."""
    run_reader_script(READ, root, tmp_path / "real", tmp_path)
    return json.loads((tmp_path / "real.json").read_text())


def test_real_lerobot_reader_loads_our_output(tmp_path: Path) -> None:
    root = tmp_path / "toy"
    write_toy(root, workers=0)
    got = _read_with_real_reader(root, tmp_path)
    frames = np.load(tmp_path / "real.npy")
    want = expected_episodes()
    assert got["num_episodes"] == len(want) and got["num_frames"] == len(want) * NUM_FRAMES and got["fps"] == 10
    assert got["video_keys"] == ["observation.image"]
    assert frames.shape == (len(want), NUM_FRAMES, SIZE, SIZE, 3)
    for e in got["episodes"]:
        ep = want[e["key"]]
        task = ep.caption or ep.task
        assert e["tasks"] == [task] and e["task"] == [task] * NUM_FRAMES
        assert e["frame_index"] == list(range(NUM_FRAMES))
        assert e["episode_of_items"] == [e["episode_index"]] * NUM_FRAMES
        assert e["frame_step"] == ep.frame_steps and e["success"] == [ep.success] * NUM_FRAMES
        # the action taken at each stored frame and the state there, padded to the dataset's one width
        action = np.zeros((NUM_FRAMES, 3), np.float32) if ep.action is None else ep.action
        assert np.array_equal(np.asarray(e["action"], np.float32), action)
        state = np.asarray(e["state"], np.float32)
        assert np.array_equal(state[:, :ep.state.shape[1]], ep.state) and not state[:, ep.state.shape[1]:].any()
        decoded = frames[e["episode_index"]].astype(int)
        err = np.abs(decoded - ep.frames.astype(int)).mean(axis=(1, 2, 3))
        assert err.max() < 3, (e["key"], err)  # the right frame (neighbours differ by 5 levels), pixel-close


def doctor(root: Path) -> dict[str, dict]:
    """lerobot-doctor's checks of a dataset, by name."""
    res = subprocess.run([str(VENV / "bin/lerobot-doctor"), "check", "--json", str(root)], capture_output=True,
                         text=True, env=_env(), timeout=600)
    report = json.loads(res.stdout[res.stdout.index("{"):])
    assert report["codebase_version"] == "v3.0"
    return {c["name"]: c for c in report["checks"]}


def test_lerobot_doctor_finds_no_failure(tmp_path: Path) -> None:
    root = tmp_path / "toy"
    write_toy(root, workers=0)
    checks = doctor(root)
    for name in ("Metadata & Format Compliance", "Temporal Consistency", "Video Integrity", "Feature Consistency",
                 "Portability"):
        assert checks[name]["severity"] == "PASS", (name, checks[name]["messages"])
    # training readiness: actions found (WARNs remain for 8-frame episodes, which a K-frame dataset is)
    assert not [c for c in checks.values() if c["severity"] == "FAIL"], checks
    assert any("Action features found" in m["message"] for m in checks["Training Readiness"]["messages"])


def test_metaworld_lerobot_output_has_actions_the_real_reader_returns(tmp_path: Path) -> None:
    """The generator's LeRobot output: actions and states on every stored frame, lerobot-doctor finds no FAIL,
    and the real reader returns the rows the generator recorded."""
    from typer.testing import CliRunner

    from vlcdata.cli import app
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes

    root = tmp_path / "mw"
    res = CliRunner().invoke(app, ["generate", "metaworld", "--tasks", "reach-v3", "--successes", "2", "--failures",
                                   "1", "--frames", "8", "--resolution", "64", "--failure-steps", "40",
                                   "--workers", "0", "--format", "lerobot", "--out", str(root), "--quiet"])
    assert res.exit_code == 0, res.output
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"]["action"]["shape"] == [4] and info["features"]["observation.state"]["shape"] == [39]
    assert not [c for c in doctor(root).values() if c["severity"] == "FAIL"]
    got = _read_with_real_reader(root, tmp_path)
    ours = LeRobotEpisodes(root)
    for e in got["episodes"]:
        want = ours.vectors(e["episode_index"], range(8))
        assert np.array_equal(np.asarray(e["action"], np.float32), want["action"])
        assert np.array_equal(np.asarray(e["state"], np.float32), want["state"])
        assert np.abs(want["action"]).max() <= 1 and np.abs(want["action"]).max() > 0


MAKE_REAL = r"""
import sys
import numpy as np
from ledataset.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
ds = LeRobotDataset.create("local/real", fps=15, root=root, robot_type="toyarm", use_videos=True, features={
    "observation.images.front": {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
    "observation.images.wrist": {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
    "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None}})
specs = [(20, "pick the cube", True), (12, "open the drawer", False), (30, "pick the cube", True)]
for e, (n, task, ok) in enumerate(specs):
    for t in range(n):
        img = np.zeros((48, 64, 3), np.uint8); img[:] = (40 + 60 * e, 20 + 5 * t, 200 - 5 * t)
        ds.add_frame({"observation.images.front": img, "observation.images.wrist": 255 - img,
                      "action": np.zeros(2, np.float32), "next.success": np.array([ok and t == n - 1]), "task": task})
    ds.save_episode()
ds.finalize()
"""


def write_with_real_lerobot(script_text: str, root: Path) -> Path:
    """Run a dataset-writing script (argv[1] = root) with LeRobot's own writer in the reader venv."""
    script = root.with_name(f"make-{root.name}.py")
    script.write_text(script_text)
    res = subprocess.run([str(VENV / "bin/python"), str(script), str(root)], capture_output=True, text=True,
                         env=_env(), timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return root


def test_ingest_a_dataset_written_by_real_lerobot(tmp_path: Path) -> None:
    """A v3.0 dataset written by LeRobot's own writer (AV1 via its defaults), ingested with --camera."""
    from typer.testing import CliRunner

    from vlcdata.cli import app
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes

    root = write_with_real_lerobot(MAKE_REAL, tmp_path / "real")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["ingest", "lerobot", "--root", str(root), "--camera", "observation.images.wrist",
                                   "--frames", "8", "--resolution", "32", "--format", "lerobot", "--workers", "0",
                                   "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    eps = LeRobotEpisodes(out)
    assert len(eps) == 3
    assert not [c for c in doctor(out).values() if c["severity"] == "FAIL"]  # the source's actions carried over
    assert all(eps.vectors(i, range(8))["action"].shape == (8, 2) for i in range(3))
    lengths = [20, 12, 30]
    for i in range(3):
        meta = eps.meta(i)
        e = meta["extra"]["lerobot_episode_index"]
        assert meta["caption"] == (None if e == 1 else "pick the cube")  # next.success never true in episode 1
        assert meta["task"] == ("open the drawer" if e == 1 else "pick the cube")
        assert meta["success"] == (e != 1) and meta["num_steps"] == lengths[e]
        assert meta["camera"] == "observation.images.wrist" and meta["embodiment"] == "toyarm"
        steps = np.round(np.linspace(0, lengths[e] - 1, 8)).astype(int)
        assert meta["frame_steps"] == steps.tolist()
        colour = eps.frames(i).reshape(8, -1, 3).mean(axis=1)
        want = 255 - np.stack([(40 + 60 * e, 20 + 5 * t, 200 - 5 * t) for t in steps])
        assert np.abs(colour - want).max() < 8


MAKE_IMAGES = r"""
import sys
import numpy as np
from ledataset.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset.create("local/img", fps=5, root=sys.argv[1], robot_type="toy", use_videos=False, features={
    "observation.images.cam": {"dtype": "image", "shape": (32, 48, 3), "names": ["height", "width", "channels"]},
    "is_success": {"dtype": "bool", "shape": (1,), "names": None}})
for e in range(2):
    for t in range(7):
        img = np.zeros((32, 48, 3), np.uint8); img[:] = (50 + 80 * e, 10 * t, 100)
        ds.add_frame({"observation.images.cam": img, "is_success": np.array([e == 0 and t > 4]), "task": f"task {e}"})
    ds.save_episode()
ds.finalize()
"""


def test_reader_handles_real_image_feature_datasets(tmp_path: Path) -> None:
    """Image (PNG-in-parquet) cameras and a per-frame `is_success` field, as LeRobot writes them."""
    from vlcdata.formats.lerobot.reader import LeRobotEpisodes

    root = write_with_real_lerobot(MAKE_IMAGES, tmp_path / "img")
    eps = LeRobotEpisodes(root)
    assert len(eps) == 2 and eps.camera == "observation.images.cam"
    assert [eps.meta(i)["caption"] for i in range(2)] == ["task 0", None]
    assert [eps.meta(i)["success"] for i in range(2)] == [True, False]
    frames = eps.frames(1, [6, 0])
    assert frames.shape == (2, 32, 48, 3) and frames[:, 0, 0].tolist() == [[130, 60, 100], [130, 0, 100]]
