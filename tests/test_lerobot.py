"""LeRobot v3.0 output (`--format lerobot`), the LeRobot reader, validate, and `vlcdata ingest lerobot`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import ListedUnits, synthetic_episode
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core.fsutil import sha256_file
from vlcdata.dataset.card import write_card
from vlcdata.dataset.manifest import read_manifest
from vlcdata.dataset.validate import validate_dataset
from vlcdata.formats.lerobot.reader import LeRobotEpisodes
from vlcdata.formats.lerobot.stored import iter_stored_lerobot
from vlcdata.formats.lerobot.video import VideoEncoder
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.pipeline.job import DatasetJob, RunFailed, write_dataset
from vlcdata.pipeline.units import WorkUnit

NUM_FRAMES = 8
SIZE = 64  # AV1 (the default codec) needs >= 64 pixels a side; smaller frames fall back to h264
UNITS = 3
PER_UNIT = 4


def toy_episode(i: int):
    """Episode i: every 5th in split val, odd ones failures (no caption), two captions. Actions on even
    episodes only and states 2 or 3 wide: the LeRobot writer pads to one width and records each one's."""
    import dataclasses

    split = "val" if i % 5 == 4 else "train"
    caption = "Reach a goal" if i % 3 else "Push the puck"
    ep = synthetic_episode(i, split=split, success=i % 2 == 0, num_frames=NUM_FRAMES, size=SIZE,
                           task="reach-v3" if i % 3 else "push-v3", caption=caption)
    t = np.arange(NUM_FRAMES, dtype=np.float32)
    action = np.stack([i + 0.1 * t, -t, np.full_like(t, 0.5)], axis=1) if i % 2 == 0 else None
    state = np.stack([t, np.full_like(t, i), *([np.ones_like(t)] if i % 3 else [])], axis=1)
    return dataclasses.replace(ep, action=action, state=state)


class ToyEpisodes(ListedUnits):
    """A few toy episodes per unit; a unit crashes if its payload's flag file exists (spawn-picklable)."""

    def read_unit(self, unit: WorkUnit, writer) -> None:
        flag = unit.payload.get("crash_flag")
        for n, i in enumerate(unit.payload["ids"]):
            if flag and os.path.exists(flag) and n == 1:
                raise RuntimeError("simulated crash mid-unit")
            writer.add(toy_episode(i))


def make_units(crash_unit: int | None = None, crash_flag: str | None = None) -> list[WorkUnit]:
    units = []
    for u in range(UNITS):
        payload = {"ids": list(range(u * PER_UNIT, (u + 1) * PER_UNIT))}
        if u == crash_unit:
            payload["crash_flag"] = crash_flag
        units.append(WorkUnit(u, f"unit{u}", payload))
    return units


def write_toy(out: Path, workers: int = 0, units: list[WorkUnit] | None = None, card: bool = False) -> dict:
    units = units or make_units()
    return write_dataset(DatasetJob(out_dir=out, source=ToyEpisodes(units), units=units,
                                    fingerprint={"toy": 1}, command="test", storage="lerobot",
                                    frame_info={"stored_frames": NUM_FRAMES, "height": SIZE, "width": SIZE},
                                    workers=workers, quiet=True, post_steps=(write_card,) if card else ()))


def dataset_files(out: Path) -> dict[str, str]:
    """sha256 of every LeRobot file (metadata, data, videos)."""
    return {p.relative_to(out).as_posix(): sha256_file(p)
            for p in sorted(out.rglob("*")) if p.is_file() and p.parts[len(out.parts)] in ("meta", "data", "videos")}


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "toy"
    write_toy(out, card=True)
    return out


def expected_episodes() -> dict[str, object]:
    return {ep.key: ep for ep in (toy_episode(i) for i in range(UNITS * PER_UNIT))}


def test_layout_and_lerobot_metadata(toy: Path) -> None:
    info = json.loads((toy / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["total_episodes"] == 12 and info["total_frames"] == 12 * NUM_FRAMES and info["total_tasks"] == 4
    video = info["features"]["observation.image"]
    assert video["dtype"] == "video" and video["shape"] == [SIZE, SIZE, 3] and video["info"]["video.codec"] == "av1"
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index", "frame_step", "success"):
        assert name in info["features"]
    assert info["features"]["action"] == {"dtype": "float32", "shape": [3], "names": None}
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [3], "names": None}
    # splits are contiguous ranges: train first, then val
    assert info["splits"] == {"train": "0:10", "val": "10:12"}
    for u in range(UNITS):
        assert (toy / f"videos/observation.image/chunk-000/file-{u:03d}.mp4").is_file()
    tasks = pq.read_table(toy / "meta/tasks.parquet")
    assert tasks.schema.pandas_metadata["index_columns"] == ["__index_level_0__"]
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("__index_level_0__").to_pylist(),
                       strict=True))
    eps = pq.read_table(toy / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(12))
    data = pq.read_table(toy / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(12 * NUM_FRAMES))
    assert data.schema.field("timestamp").type == pa.float32()
    want = expected_episodes()
    row = 0
    for e in eps:
        ep = want[e["vlc/key"]]
        assert (e["dataset_from_index"], e["dataset_to_index"]) == (row, row + NUM_FRAMES)
        rows = data.slice(row, NUM_FRAMES).to_pydict()
        assert rows["episode_index"] == [e["episode_index"]] * NUM_FRAMES
        assert rows["frame_step"] == ep.frame_steps
        assert np.allclose(rows["timestamp"], np.arange(NUM_FRAMES) / 10)
        # the task: the caption, or the task name for a caption-less failure
        assert task_of[rows["task_index"][0]] == e["tasks"][0] == (ep.caption or ep.task)
        assert e["success"] == ep.success and e["negative"] == (ep.caption is None)
        assert rows["success"] == [ep.success] * NUM_FRAMES
        # one row per stored frame; narrower (or no) rows zero-padded, the episode's own width recorded
        width = 0 if ep.action is None else 3
        assert e["vlc/action_dim"] == width and e["vlc/state_dim"] == ep.state.shape[1]
        want_action = np.zeros((NUM_FRAMES, 3), np.float32) if ep.action is None else ep.action
        assert np.array_equal(np.asarray(rows["action"], np.float32), want_action)
        assert np.array_equal(np.asarray(rows["observation.state"], np.float32)[:, :ep.state.shape[1]], ep.state)
        row += NUM_FRAMES
    stats = json.loads((toy / "meta/stats.json").read_text())
    assert set(stats["observation.image"]) >= {"min", "max", "mean", "std", "count", "q01", "q50", "q99"}
    assert np.asarray(stats["observation.image"]["mean"]).shape == (3, 1, 1)
    pixels = np.concatenate([ep.frames for ep in want.values()]).reshape(-1, 3) / 255.0
    assert np.allclose(np.ravel(stats["observation.image"]["mean"]), pixels.mean(axis=0), atol=1e-9)
    assert np.allclose(np.ravel(stats["observation.image"]["std"]), pixels.std(axis=0), atol=1e-9)
    assert np.allclose(np.ravel(stats["observation.image"]["max"]), pixels.max(axis=0))
    assert stats["observation.image"]["count"] == [12 * NUM_FRAMES]
    assert stats["frame_step"]["max"] == [2 * (NUM_FRAMES - 1)]
    assert stats["action"]["max"] == [float(np.float32(10 + 0.1 * (NUM_FRAMES - 1))), 0.0, 0.5]  # per dimension
    assert len(stats["observation.state"]["q50"]) == 3 and stats["observation.state"]["count"] == [96]
    assert data.schema.field("action").type == pa.list_(pa.float32(), 3)


def test_round_trip_through_the_reader(toy: Path) -> None:
    eps = LeRobotEpisodes(toy)
    want = expected_episodes()
    assert len(eps) == len(want) and eps.ours
    seen = set()
    for i in range(len(eps)):
        meta = eps.meta(i)
        ep = want[meta["key"]]
        seen.add(meta["key"])
        for field in ("caption", "success", "task", "split", "frame_steps", "num_steps", "fps", "dataset",
                      "source", "embodiment", "camera", "group", "extra"):
            assert meta[field] == getattr(ep, field), field
        assert meta["num_frames"] == NUM_FRAMES and (meta["height"], meta["width"]) == (SIZE, SIZE)
        vectors = eps.vectors(i, [0, 5, 7])  # each episode's own rows, without the padding
        assert set(vectors) == ({"action", "state"} if ep.action is not None else {"state"})
        for field, rows in vectors.items():
            assert np.array_equal(rows, getattr(ep, field)[[0, 5, 7]]), field
        frames = eps.frames(i)
        assert frames.dtype == np.uint8 and frames.shape == (NUM_FRAMES, SIZE, SIZE, 3)
        err = np.abs(frames.astype(int) - ep.frames.astype(int)).mean(axis=(1, 2, 3))
        assert err.max() < 3, err
        # random access in any order (and repeats) decodes the same frames as a full pass
        pos = [7, 0, 3, 3, 5]
        assert np.array_equal(eps.frames(i, pos), frames[pos])
    assert seen == set(want)


def test_card_and_stored_episode_view(toy: Path) -> None:
    assert (toy / "README.md").is_file() and (toy / "contact_sheet.png").is_file()
    sample = list(iter_stored_lerobot(toy, limit=3))
    assert len(sample) == 3 and len({s.key for s in sample}) == 3
    assert sample[0].frames([0, sample[0].num_frames - 1]).shape == (2, SIZE, SIZE, 3)


def test_validate_accepts_output_and_catches_damage(toy: Path, tmp_path: Path) -> None:
    assert validate_dataset(toy, quiet=True) == []
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(toy, bad)
    video = bad / "videos/observation.image/chunk-000/file-001.mp4"
    blob = bytearray(video.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    video.write_bytes(bytes(blob))
    (bad / "meta/info.json").unlink()
    problems = validate_dataset(bad, quiet=True)
    assert any("file-001.mp4: sha256 mismatch" in p for p in problems)
    assert any("info.json: missing" in p for p in problems)

    shifted = tmp_path / "shifted"  # an episode boundary off by half a frame: files intact, lookups wrong
    shutil.copytree(toy, shifted)
    path = shifted / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    col = "videos/observation.image/from_timestamp"
    values = table.column(col).to_pylist()
    values[3] += 0.05
    table = table.set_column(table.column_names.index(col), col, pa.array(values, pa.float64()))
    pq.write_table(table, path)
    problems = validate_dataset(shifted, quiet=True)
    assert any(p.startswith("episode 3: observation.image spans") for p in problems), problems


def test_parallel_write_equals_inline_write(toy: Path, tmp_path: Path) -> None:
    out = tmp_path / "parallel"
    write_toy(out, workers=2)
    assert dataset_files(out) == dataset_files(toy)


def test_crash_mid_run_then_rerun_gives_the_same_dataset(toy: Path, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    flag = tmp_path / "crash"
    flag.touch()
    with pytest.raises((RunFailed, RuntimeError)):  # inline runs (workers=0) re-raise the unit's error
        write_toy(out, units=make_units(crash_unit=1, crash_flag=str(flag)))
    assert not (out / "meta/info.json").exists() and not (out / "manifest.json").exists()
    assert not list((out / "videos").rglob("file-001.mp4"))  # the crashed unit left no file behind
    flag.unlink()
    write_toy(out, units=make_units(crash_unit=1, crash_flag=str(flag)))
    assert dataset_files(out) == dataset_files(toy)
    # a crash during finalize (info.json not yet written) is repaired by a rerun
    (out / "meta/info.json").unlink()
    (out / "meta/stats.json").unlink()
    write_toy(out, units=make_units(crash_unit=1, crash_flag=str(flag)))
    assert dataset_files(out) == dataset_files(toy)


def _run(*args: str):
    return CliRunner().invoke(app, list(args))


def test_ingest_our_lerobot_output_back(toy: Path, tmp_path: Path) -> None:
    out = tmp_path / "wds"
    res = _run("ingest", "lerobot", "--root", str(toy), "--out", str(out), "--frames", str(NUM_FRAMES),
               "--resolution", str(SIZE), "--workers", "2", "--episodes-per-unit", "5", "--quiet")
    assert res.exit_code == 0, res.output
    want = expected_episodes()
    got = {}
    for shard in read_manifest(out)["shards"]:
        for ep in iter_stored(out / shard["file"]):
            got[ep.key] = ep
    assert set(got) == set(want)
    for key, stored in got.items():
        ep = want[key]
        for field in ("caption", "success", "task", "split", "frame_steps", "num_steps"):
            assert stored.meta[field] == getattr(ep, field), field
        assert np.abs(stored.frames().astype(int) - ep.frames.astype(int)).mean() < 4
        # action / state back to their own widths; an episode without actions writes no `action` member field
        assert ("action" in stored.meta) == (ep.action is not None)
        if ep.action is not None:
            assert np.array_equal(np.asarray(stored.meta["action"], np.float32), ep.action)
        assert np.array_equal(np.asarray(stored.meta["state"], np.float32), ep.state)


def build_v21(root: Path, episodes: list[dict], fps: int = 15, size: tuple[int, int] = (24, 40)) -> None:
    """A LeRobot v2.1 dataset as LeRobot 0.3 lays it out (per-episode parquet and mp4, jsonl metadata)."""
    key = "observation.images.top"
    h, w = size
    (root / "meta").mkdir(parents=True)
    tasks = sorted({e["task"] for e in episodes})
    info = {
        "codebase_version": "v2.1", "robot_type": "toyarm", "total_episodes": len(episodes),
        "total_frames": sum(e["length"] for e in episodes), "total_tasks": len(tasks), "total_videos": len(episodes),
        "total_chunks": 1, "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            key: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]},
            "action": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
            "next.success": {"dtype": "bool", "shape": [1], "names": None},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                   for i, t in enumerate(tasks)))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": i, "tasks": [e["task"]], "length": e["length"]}) + "\n"
        for i, e in enumerate(episodes)))
    index = 0
    for i, e in enumerate(episodes):
        n = e["length"]
        data = root / f"data/chunk-000/episode_{i:06d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({
            "action": pa.array([[0.0, 0.0]] * n, pa.list_(pa.float32(), 2)),
            "next.success": pa.array([e["success"] and t == n - 1 for t in range(n)]),
            "timestamp": pa.array(np.arange(n) / fps, pa.float32()),
            "frame_index": pa.array(range(n), pa.int64()), "episode_index": pa.array([i] * n, pa.int64()),
            "index": pa.array(range(index, index + n), pa.int64()),
            "task_index": pa.array([tasks.index(e["task"])] * n, pa.int64()),
        }), data)
        index += n
        enc = VideoEncoder(root / f"videos/chunk-000/{key}/episode_{i:06d}.mp4", fps, codec="libx264", gop=10)
        enc.add(e["frames"])
        enc.close()


def v21_frames(i: int, n: int, h: int = 24, w: int = 40) -> np.ndarray:
    """Episode i's frames: a uniform colour that encodes (episode, frame)."""
    f = np.zeros((n, h, w, 3), np.uint8)
    for t in range(n):
        f[t] = (40 + 60 * i, 20 + 5 * t, 200 - 5 * t)
    return f


def test_ingest_handbuilt_v21_dataset(tmp_path: Path) -> None:
    root = tmp_path / "toy_v21"
    specs = [{"task": "pick the cube", "length": 20, "success": True},
             {"task": "open the drawer", "length": 6, "success": False},  # next.success never true: failure
             {"task": "pick the cube", "length": 30, "success": True}]
    for i, s in enumerate(specs):
        s["frames"] = v21_frames(i, s["length"])
    build_v21(root, specs)

    eps = LeRobotEpisodes(root)
    assert len(eps) == 3 and eps.camera == "observation.images.top" and not eps.ours
    assert [eps.meta(i)["caption"] for i in range(3)] == ["pick the cube", None, "pick the cube"]
    assert [eps.meta(i)["success"] for i in range(3)] == [True, False, True]
    assert np.abs(eps.frames(2, [29, 0, 15]).astype(int) - specs[2]["frames"][[29, 0, 15]].astype(int)).max() < 8

    out = tmp_path / "out"
    k = 10
    res = _run("ingest", "lerobot", "--root", str(root), "--out", str(out), "--frames", str(k), "--resolution", "16",
               "--workers", "0", "--format", "lerobot", "--quiet")
    assert res.exit_code == 0, res.output
    assert validate_dataset(out, quiet=True) == []
    got = LeRobotEpisodes(out)
    assert len(got) == 3
    by_idx = {got.meta(j)["extra"]["lerobot_episode_index"]: j for j in range(3)}
    for i, s in enumerate(specs):
        meta = got.meta(by_idx[i])
        steps = np.round(np.linspace(0, s["length"] - 1, k)).astype(int)
        assert meta["frame_steps"] == steps.tolist() and meta["num_steps"] == s["length"]
        assert meta["caption"] == (s["task"] if s["success"] else None) and meta["task"] == s["task"]
        assert meta["dataset"] == "toy_v21" and meta["source"] == "lerobot" and meta["embodiment"] == "toyarm"
        assert meta["fps"] == 15
        frames = got.frames(by_idx[i])
        assert frames.shape == (k, 16, 16, 3)
        want = s["frames"][steps, 0, 0].astype(int)  # uniform colour: the centre crop keeps it
        assert np.abs(frames.reshape(k, -1, 3).mean(axis=1) - want).max() < 8


def test_user_mistakes_are_one_line_errors(toy: Path, tmp_path: Path) -> None:
    res = _run("ingest", "lerobot", "--root", str(toy), "--repo-id", "lerobot/pusht", "--out", str(tmp_path / "x"))
    assert res.exit_code == 2 and "exactly one of --root" in res.output
    res = _run("ingest", "lerobot", "--root", str(toy), "--camera", "observation.images.nope",
               "--out", str(tmp_path / "x"))
    assert res.exit_code == 2 and "no camera 'observation.images.nope'" in res.output
    (tmp_path / "plain").mkdir()
    res = _run("ingest", "lerobot", "--root", str(tmp_path / "plain"), "--out", str(tmp_path / "x"))
    assert res.exit_code == 2 and "not a LeRobot dataset" in res.output
    res = _run("ingest", "lerobot", "--root", str(tmp_path), "--out", str(tmp_path / "x"))  # --out inside --root
    assert res.exit_code == 2 and "lies inside the input --root" in res.output
    os.environ["HF_HUB_OFFLINE"] = "1"
    res = _run("ingest", "lerobot", "--repo-id", "lerobot/definitely-not-cached-here", "--out", str(tmp_path / "y"))
    assert res.exit_code == 2 and "cannot download lerobot/definitely-not-cached-here" in res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize("codec,gop", [("libsvtav1", 2), ("libx264", 5)])
def test_video_repeated_frames_and_random_access(tmp_path: Path, codec: str, gop: int) -> None:
    """Short episodes repeat stored frames; every frame must come back at its own timestamp, in any order."""
    from vlcdata.formats.lerobot.video import VideoFile

    order = [0, 1, 1, 2, 2, 3, 3, 4, 5, 5, 5, 6]
    base = np.zeros((7, 64, 64, 3), np.uint8)
    for t in range(7):
        base[t] = (20 + 30 * t, 200 - 25 * t, 90)
    enc = VideoEncoder(tmp_path / "v.mp4", 10, codec=codec, gop=gop)
    assert enc.add(base[order]) == 0
    enc.close()
    assert enc.codec == codec
    vf = VideoFile(tmp_path / "v.mp4")
    for positions in (range(12), [11, 3, 0, 7, 7, 1], [5, 6, 8, 10], [0, 2, 4, 6, 8, 10], [1, 9, 10, 11]):
        got = vf.frames_at([p / 10 for p in positions])
        want = base[[order[p] for p in positions]]
        assert np.abs(got.astype(int) - want.astype(int)).mean(axis=(1, 2, 3)).max() < 3


def test_foreign_v3_dataset_uses_tasks_and_per_frame_success(toy: Path, tmp_path: Path) -> None:
    """A v3.0 dataset without this project's columns: task string = caption, per-frame `success` flags failures."""
    import shutil

    root = tmp_path / "foreign"
    shutil.copytree(toy, root, ignore=shutil.ignore_patterns(".vlcdata", "manifest.json", "README.md", "*.png"))
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    table = table.drop_columns([c for c in table.column_names if c.startswith("vlc/") or c in ("success",
                                                                                              "negative")])
    pq.write_table(table, path)
    eps = LeRobotEpisodes(root)
    assert not eps.ours and len(eps) == 12
    original = LeRobotEpisodes(toy)
    for i in range(len(eps)):
        mine, theirs = original.meta(i), eps.meta(i)
        assert theirs["success"] == mine["success"]
        assert theirs["caption"] == (mine["caption"] if mine["success"] else None)
        assert theirs["task"] == (mine["caption"] or mine["task"]) and theirs["split"] == mine["split"]
        assert theirs["key"] == f"lerobot_foreign_{mine['split']}_{i:06d}"
        assert theirs["frame_steps"] == list(range(NUM_FRAMES)) and theirs["fps"] == 10
        assert np.array_equal(eps.frames(i, [2, 5]), original.frames(i, [2, 5]))
