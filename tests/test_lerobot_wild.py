"""LeRobot datasets as other projects publish them: the quirks of NVIDIA GR00T's v2.0 sample data (a declared
camera that is not on disk, float fps, no frame_index column, "valid" beside the instruction, `splits` naming
100 episodes for 5), and broken metadata (zero-byte or invalid JSON, hostile path templates). Every defect is
one `error:` line (exit 2) or one rejected episode with its reason; never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.dataset.manifest import read_manifest
from vlcdata.formats.lerobot.reader import LeRobotEpisodes
from vlcdata.formats.lerobot.video import VideoEncoder
from vlcdata.formats.webdataset.reader import iter_stored

MISSING, PRESENT = "observation.images.egoview", "observation.images.ego_view"
LENGTHS = [12, 9, 15]
INSTRUCTIONS = ["pick the pear from the counter and place it in the plate",
                "pick the salt from the counter and place it in the plate",
                "pick the cupcake from the counter and place it in the plate"]


def colour(e: int, t: int) -> tuple[int, int, int]:
    return 40 + 60 * e, 20 + 10 * t, 200 - 8 * t


def action(e: int, t: int) -> list[float]:
    return [e + 0.5, t / 4, -1.0]


def state(e: int, t: int) -> list[float]:
    return [t * 0.25, float(e), 2.0, -0.5]


def build_groot_like(root: Path) -> Path:
    """A v2.0 dataset laid out as GR00T's demo_data/robot_sim.PickNPlace: two declared cameras of which only
    the second has videos, fps 20.0, float64 action/state, no frame_index, tasks [instruction, "valid"]."""
    (root / "meta").mkdir(parents=True)
    video = {"dtype": "video", "names": ["height", "width", "channel"],
             "video_info": {"video.fps": 20.0, "video.codec": "h264", "video.pix_fmt": "yuv420p"}}
    info = {
        "codebase_version": "v2.0", "robot_type": "GR1ArmsOnly", "total_episodes": 3, "total_frames": sum(LENGTHS),
        "total_tasks": 4, "total_videos": 2, "total_chunks": 0, "chunks_size": 1000, "fps": 20.0,
        "splits": {"train": "0:100"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            MISSING: {**video, "shape": [80, 128, 3]}, PRESENT: {**video, "shape": [32, 32, 3]},
            "observation.state": {"dtype": "float64", "shape": [4], "names": [f"motor_{i}" for i in range(4)]},
            "action": {"dtype": "float64", "shape": [3], "names": [f"motor_{i}" for i in range(3)]},
            "timestamp": {"dtype": "float64", "shape": [1]},
            "annotation.human.validity": {"dtype": "int64", "shape": [1]},
            "task_index": {"dtype": "int64", "shape": [1]}, "episode_index": {"dtype": "int64", "shape": [1]},
            "index": {"dtype": "int64", "shape": [1]},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in
                                                   enumerate([*INSTRUCTIONS, "valid"])))
    (root / "meta/episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e, "tasks": [INSTRUCTIONS[e], "valid"] if e != 1 else ["valid", INSTRUCTIONS[e]],
                    "length": n}) + "\n" for e, n in enumerate(LENGTHS)))
    index = 0
    for e, n in enumerate(LENGTHS):
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({
            "observation.state": pa.array([state(e, t) for t in range(n)], pa.list_(pa.float64())),
            "action": pa.array([action(e, t) for t in range(n)], pa.list_(pa.float64())),
            "timestamp": pa.array(np.arange(n) / 20.0, pa.float64()),
            "annotation.human.validity": pa.array([1] * n, pa.int64()),
            "task_index": pa.array([e] * n, pa.int64()), "episode_index": pa.array([e] * n, pa.int64()),
            "index": pa.array(range(index, index + n), pa.int64()),
        }), path)
        index += n
        frames = np.zeros((n, 32, 32, 3), np.uint8)
        for t in range(n):
            frames[t] = colour(e, t)
        enc = VideoEncoder(root / f"videos/chunk-000/{PRESENT}/episode_{e:06d}.mp4", 20, codec="libx264", gop=4)
        enc.add(frames)
        enc.close()
    return root


@pytest.fixture(scope="module")
def groot(tmp_path_factory) -> Path:
    return build_groot_like(tmp_path_factory.mktemp("groot") / "robot_sim.PickNPlace")


def ingest(*args: str):
    return CliRunner().invoke(app, ["ingest", "lerobot", *args])


def one_line_error(res, message: str, code: int = 2) -> None:
    assert res.exit_code == code, res.output
    assert res.output.startswith("error: ") and res.output.count("\n") == 1, res.output
    assert message in res.output and "Traceback" not in res.output, res.output


def test_reader_reads_the_gr00t_layout(groot: Path) -> None:
    eps = LeRobotEpisodes(groot)
    assert eps.camera == PRESENT  # the first declared camera whose files exist
    assert len(eps) == 3 and eps.fps == 20.0
    metas = [eps.meta(i) for i in range(3)]
    assert [m["caption"] for m in metas] == INSTRUCTIONS  # "valid" is an annotation, wherever it is listed
    assert [m["split"] for m in metas] == ["train"] * 3  # "0:100" for 3 episodes
    assert metas[1]["extra"]["tasks"] == ["valid", INSTRUCTIONS[1]]
    got = eps.vectors(2, [14, 0, 7])  # file order is frame order without a frame_index column
    assert got["action"].tolist() == [action(2, t) for t in (14, 0, 7)]
    assert got["state"].tolist() == [state(2, t) for t in (14, 0, 7)]
    frames = eps.frames(2, [14, 0])
    assert np.abs(frames.reshape(2, -1, 3).mean(1) - [colour(2, 14), colour(2, 0)]).max() < 8


def test_ingest_without_camera_takes_the_camera_that_is_there(groot: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = ingest("--root", str(groot), "--out", str(out), "--frames", "5", "--resolution", "16", "--workers", "0",
                 "--format", "lerobot", "--quiet")
    assert res.exit_code == 0, res.output
    m = read_manifest(out)
    assert m["totals"]["episodes"] == 3 and m["rejected"] == [] and m["config"]["camera"] == PRESENT
    assert m["config"]["split_rule"] == "source"
    got = LeRobotEpisodes(out)
    for i in range(3):
        meta = got.meta(i)
        e = meta["extra"]["lerobot_episode_index"]
        steps = np.round(np.linspace(0, LENGTHS[e] - 1, 5)).astype(int).tolist()
        assert meta["caption"] == INSTRUCTIONS[e] and meta["fps"] == 20.0 and meta["frame_steps"] == steps
        vectors = got.vectors(i, range(5))
        assert vectors["action"].tolist() == [action(e, t) for t in steps]
        assert vectors["state"].tolist() == [state(e, t) for t in steps]


def test_camera_choices_and_a_camera_without_files(groot: Path, tmp_path: Path) -> None:
    res = ingest("--root", str(groot), "--out", str(tmp_path / "a"), "--camera", "observation.images.front")
    one_line_error(res, f"no camera 'observation.images.front'; choose one of {MISSING}, {PRESENT} "
                        f"(with files on disk: {PRESENT})")
    # naming the declared-but-absent camera: every episode rejected with the missing file named, one line
    res = ingest("--root", str(groot), "--out", str(tmp_path / "b"), "--camera", MISSING, "--workers", "0",
                 "--quiet")
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert "no episode was stored (3 items rejected" in res.output and "video file missing" in res.output


def _broken(groot: Path, tmp_path: Path, rel: str, content: str | bytes) -> Path:
    root = tmp_path / "broken"
    shutil.copytree(groot, root)
    path = root / rel
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return root


def _info_with(groot: Path, **changes) -> str:
    info = json.loads((groot / "meta/info.json").read_text())
    return json.dumps({**info, **changes})


@pytest.mark.parametrize("rel,content,message", [
    ("meta/info.json", b"", "meta/info.json: empty file (not JSON)"),
    ("meta/info.json", '{"fps": 20.0,', "meta/info.json: not valid JSON (Expecting property name"),
    ("meta/info.json", "[1, 2]", "meta/info.json: not a JSON object"),
    ("meta/episodes.jsonl", b"", "meta/episodes.jsonl: empty file (no JSON lines)"),
    ("meta/episodes.jsonl", '{"episode_index": 0, "length": 4}\n{"episode_index": 1,\n',
     "meta/episodes.jsonl line 2: not valid JSON"),
    ("meta/episodes.jsonl", '{"episode_index": 0}\n', "meta/episodes.jsonl line 1: length None is not a frame count"),
    ("meta/episodes.jsonl", '{"episode_index": 0, "length": 3, "tasks": [1]}\n', "tasks [1] is not a list of strings"),
    ("meta/episodes.jsonl", '{"episode_index": 0, "length": 3, "task_index": 0}\n',
     "meta/tasks.jsonl: empty file (no JSON lines)"),  # with tasks.jsonl emptied below
])
def test_broken_metadata_is_one_error_line(groot: Path, tmp_path: Path, rel: str, content, message: str) -> None:
    root = _broken(groot, tmp_path, rel, content)
    if "task_index" in str(content):
        (root / "meta/tasks.jsonl").write_bytes(b"")
    one_line_error(ingest("--root", str(root), "--out", str(tmp_path / "o")), message)


@pytest.mark.parametrize("changes,message", [
    ({"fps": "twenty"}, "fps must be a positive number, got 'twenty'"),
    ({"fps": 0}, "fps must be a positive number, got 0"),
    ({"chunks_size": 0}, "chunks_size must be a positive integer, got 0"),
    ({"features": []}, "`features` must map feature names to objects"),
    ({"splits": {"train": "0-100"}}, "split 'train' range '0-100' is not START:STOP"),
    ({"splits": {"../x": "0:3"}}, "split name '../x' must be letters, digits, _ or -"),
    ({"data_path": "/etc/episode_{episode_index:06d}.parquet"}, "must be a relative path under the dataset root"),
    ({"video_path": "../{video_key}/episode_{episode_index:06d}.mp4"}, "must be a relative path under the dataset"),
    ({"data_path": "data/{episode_index.real}.parquet"}, "placeholder {episode_index.real} is not one of "
                                                         "{episode_chunk}, {episode_index}"),
    ({"data_path": "data/{episode_index[0]}.parquet"}, "placeholder {episode_index[0]} is not one of"),
    ({"data_path": "data/{0}.parquet"}, "placeholder {0} is not one of"),
    ({"data_path": "data/{}.parquet"}, "placeholder {} is not one of"),
    ({"data_path": "data/{root}.parquet"}, "placeholder {root} is not one of"),
    ({"data_path": "data/{episode_index!r}.parquet"}, "{episode_index} may only carry an integer width"),
    ({"data_path": "data/{episode_index:>{episode_chunk}}.parquet"}, "may only carry an integer width"),
    ({"data_path": "data/{episode_index:06d.parquet"}, "data_path 'data/{episode_index:06d.parquet'"),
    ({"video_path": "videos/episode_{episode_index:06d}.mp4"}, "lacks {video_key}"),
    ({"video_path": "videos/{video_key:>9}/{episode_index}.mp4"}, "{video_key} may only carry an integer width"),
])
def test_bad_info_fields_and_templates_are_one_error_line(groot: Path, tmp_path: Path, changes, message) -> None:
    root = _broken(groot, tmp_path, "meta/info.json", _info_with(groot, **changes))
    one_line_error(ingest("--root", str(root), "--out", str(tmp_path / "o")), message)


def test_a_camera_key_that_leaves_the_root_rejects_its_episodes(groot: Path, tmp_path: Path) -> None:
    """A feature key is data: rendered into video_path it must still stay under the root."""
    info = json.loads((groot / "meta/info.json").read_text())
    info["features"] = {"../../../etc": info["features"][PRESENT], **info["features"]}
    root = _broken(groot, tmp_path, "meta/info.json", json.dumps(info))
    eps = LeRobotEpisodes(root)
    assert eps.camera == PRESENT  # not a camera whose files exist
    res = ingest("--root", str(root), "--camera", "../../../etc", "--out", str(tmp_path / "o"), "--workers", "0",
                 "--max-bad", "1", "--quiet")
    reasons = [f"path 'videos/chunk-000/../../../etc/episode_00000{i}.mp4' is not under the dataset root"
               for i in range(3)]
    # nothing stored: one error line naming the first reason, exit 1; every episode's reason is in the records
    one_line_error(res, f"no episode was stored (3 items rejected; first: episode 0: {reasons[0]})", code=1)
    records = sorted((tmp_path / "o" / ".vlcdata" / "done").glob("*.json"))
    assert [r["reason"] for p in records for r in json.loads(p.read_text())["rejected"]] == reasons


def test_v3_defects(tmp_path: Path) -> None:
    """v3.0 as written by this project, then damaged: a zero-byte episodes parquet is one error line; an
    episode whose data chunk index is not an index is rejected with that reason; an empty dataset stays
    the clean error it was."""
    from test_lerobot import write_toy

    toy = tmp_path / "toy"
    write_toy(toy)
    zero = tmp_path / "zero"
    shutil.copytree(toy, zero)
    (zero / "meta/episodes/chunk-000/file-000.parquet").write_bytes(b"")
    one_line_error(ingest("--root", str(zero), "--out", str(tmp_path / "o1")), "unreadable parquet")

    bad = tmp_path / "bad"
    shutil.copytree(toy, bad, ignore=shutil.ignore_patterns(".vlcdata", "manifest.json"))
    path = bad / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    chunks = table.column("data/chunk_index").to_pylist()
    chunks[2] = -1
    table = table.set_column(table.column_names.index("data/chunk_index"), "data/chunk_index",
                             pa.array(chunks, pa.int64()))
    pq.write_table(table, path)
    out = tmp_path / "o2"
    res = ingest("--root", str(bad), "--out", str(out), "--workers", "0", "--frames", "8", "--resolution", "64",
                 "--quiet")
    assert res.exit_code == 0, res.output
    m = read_manifest(out)
    assert m["rejected"] == [{"unit": "episodes-000000-000012", "item": "episode 2",
                              "reason": "chunk_index -1 is not a non-negative integer"}]
    assert m["totals"]["episodes"] == 11
    keys = [ep.key for s in m["shards"] for ep in iter_stored(out / s["file"])]
    assert len(keys) == 11

    empty = tmp_path / "empty"
    shutil.copytree(toy, empty)
    shutil.rmtree(empty / "meta/episodes")
    one_line_error(ingest("--root", str(empty), "--out", str(tmp_path / "o3")), "no meta/episodes/chunk-*/file-*")


# ---- round 2: datasets as people publish them (issue 25) -------------------------------------------------------

RED, YELLOW = "pick up the red box", "pick up the yellow box"
LFS_POINTER = ("version https://git-lfs.github.com/spec/v1\n"
               "oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e2ca24d17e2393\nsize 912345\n")


def _ingest_ok(root: Path, out: Path, *extra: str):
    res = ingest("--root", str(root), "--out", str(out), "--frames", "4", "--resolution", "16", "--workers", "0",
                 *extra)
    assert res.exit_code == 0, res.output
    return res, read_manifest(out)


def _captions(out: Path) -> dict[int, str | None]:
    m = read_manifest(out)
    return {json.loads(json.dumps(ep.meta))["extra"]["lerobot_episode_index"]: ep.meta["caption"]
            for s in m["shards"] if s["file"].endswith(".tar") for ep in iter_stored(out / s["file"])}


def test_per_frame_task_index_decides_the_caption(tmp_path: Path) -> None:
    """A v3.0 set carrying both meta/episodes.jsonl and meta/episodes/*.parquet whose parquet names the wrong
    task for 3 of 6 episodes: captions follow the frames' task_index (as LeRobot's reader does); one warning
    line with the count; the manifest (and so the card) records it."""
    from lerobot_fixtures import build_v3

    eps = [{"length": 6, "task": RED, **({"meta_task": YELLOW} if e in (1, 3, 4) else {})} for e in range(6)]
    root = build_v3(tmp_path / "boxes", eps, episodes_jsonl=True)
    res, m = _ingest_ok(root, tmp_path / "out")
    line = ("warning: boxes: 3 of 6 episodes name another task in meta/episodes/*.parquet than their frames' "
            f"task_index (e.g. episode 1: {RED!r} by task_index, {YELLOW!r} in meta/episodes/*.parquet); "
            "captions follow task_index, as LeRobot's reader does")
    assert line in res.output.splitlines(), res.output
    assert _captions(tmp_path / "out") == dict.fromkeys(range(6), RED)
    check = m["sources"]["lerobot/boxes"]["caption_disagreements"]
    assert check["episodes"] == 3 and check["caption_from"] == "per-frame task_index"
    assert [d["episode"] for d in check["first"]] == [1, 3, 4]
    assert check["first"][0] == {"episode": 1, "caption": RED, "meta/episodes/*.parquet": YELLOW}
    assert "caption_disagreements" in (tmp_path / "out/README.md").read_text()


def test_an_all_black_camera_episode_is_rejected_naming_the_cameras_with_content(tmp_path: Path) -> None:
    """Two cameras; the default one is all black in episode 0: that episode is rejected at ingest (validate
    would fail the dataset), the reason names the camera that has content; the rest validates."""
    from lerobot_fixtures import build_v3

    cams = ("observation.images.cam_high", "observation.images.cam_wrist")
    root = build_v3(tmp_path / "two", [{"length": 6, "task": RED, **({"black": (0,)} if e == 0 else {})}
                                       for e in range(4)], cameras=cams)
    out = tmp_path / "out"
    _, m = _ingest_ok(root, out, "--format", "lerobot", "--resolution", "64", "--quiet")
    reason = ("camera observation.images.cam_high is all black in the 4 frames read (validate rejects all-black "
              "episodes); cameras with content in this episode: observation.images.cam_wrist (choose one with "
              "--camera)")
    assert m["rejected"] == [{"unit": "episodes-000000-000004", "item": "episode 0", "reason": reason}]
    assert m["totals"]["episodes"] == 3
    res = CliRunner().invoke(app, ["validate", str(out)])
    assert res.exit_code == 0, res.output


def test_a_rerun_retries_episodes_whose_files_came_back(tmp_path: Path) -> None:
    """Videos missing -> nothing stored, and the error says how a rerun treats it; after the files are
    restored, the identical command stores them (the cached rejection is stale: its files changed)."""
    from lerobot_fixtures import build_v2

    root = build_v2(tmp_path / "ds", [{"length": 5, "task": RED}, {"length": 7, "task": YELLOW}])
    videos = sorted(root.glob("videos/*/*/*.mp4"))
    aside = tmp_path / "aside"
    aside.mkdir()
    for v in videos:
        v.rename(aside / v.name)
    args = ("--root", str(root), "--out", str(tmp_path / "out"), "--frames", "3", "--resolution", "16",
            "--workers", "0", "--quiet")
    first = ingest(*args)
    one_line_error(first, f"no episode was stored (2 items rejected; first: episode 0: {videos[0]}: video file "
                          "missing); after fixing the source, rerun the same command: rejected items are retried "
                          "when their files change (--overwrite retries everything)", code=1)
    again = ingest(*args)  # nothing changed: the same answer
    assert again.exit_code == 1 and again.output == first.output
    for v in videos:
        (aside / v.name).rename(v)
    res = ingest(*args)
    assert res.exit_code == 0, res.output
    m = read_manifest(tmp_path / "out")
    assert m["totals"]["episodes"] == 2 and m["rejected"] == []


def test_git_lfs_pointers_are_named(groot: Path, tmp_path: Path) -> None:
    """A clone without git-lfs: pointer files in place of info.json, the videos or one video."""
    root = _broken(groot, tmp_path, "meta/info.json", LFS_POINTER)
    one_line_error(ingest("--root", str(root), "--out", str(tmp_path / "o1")),
                   f"{root}/meta/info.json: this is a Git LFS pointer, not the file: run `git lfs pull`")
    shutil.rmtree(root)
    rel = f"videos/chunk-000/{PRESENT}/episode_000000.mp4"
    root = _broken(groot, tmp_path, rel, LFS_POINTER)
    one_line_error(ingest("--root", str(root), "--out", str(tmp_path / "o2"), "--camera", PRESENT),
                   f"{rel}: this is a Git LFS pointer, not the file: run `git lfs pull` in {root}")
    (root / rel).unlink()
    shutil.copy(groot / rel, root / rel)
    (root / f"videos/chunk-000/{PRESENT}/episode_000002.mp4").write_text(LFS_POINTER)
    (root / "data/chunk-000/episode_000001.parquet").write_text(LFS_POINTER)
    _, m = _ingest_ok(root, tmp_path / "o3", "--quiet", "--max-bad", "1")
    assert [r["reason"] for r in m["rejected"]] == [
        f"{root}/data/chunk-000/episode_000001.parquet: this is a Git LFS pointer, not the file: run `git lfs pull`",
        f"{root}/videos/chunk-000/{PRESENT}/episode_000002.mp4: this is a Git LFS pointer, not the file: "
        "run `git lfs pull`"]


def test_chunk_index_in_a_v21_template_is_read_as_episode_chunk(tmp_path: Path) -> None:
    from lerobot_fixtures import build_v2

    root = build_v2(tmp_path / "alias", [{"length": 5, "task": RED}, {"length": 6, "task": YELLOW}],
                    data_path="data/chunk-{chunk_index:03d}/episode_{episode_index:06d}.parquet",
                    video_path="videos/chunk-{chunk_index:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    assert (root / "data/chunk-000/episode_000001.parquet").is_file()
    _, m = _ingest_ok(root, tmp_path / "out", "--quiet")
    assert m["totals"]["episodes"] == 2 and _captions(tmp_path / "out") == {0: RED, 1: YELLOW}


def test_root_one_level_too_high_suggests_the_dataset(groot: Path, tmp_path: Path) -> None:
    one_line_error(ingest("--root", str(groot.parent), "--out", str(tmp_path / "o")),
                   f"{groot.parent} is not a LeRobot dataset (no meta/info.json); one level down is a dataset: "
                   f"--root {groot}")


def test_a_camera_suffix_that_matches_one_key_is_accepted(groot: Path, tmp_path: Path) -> None:
    _, m = _ingest_ok(groot, tmp_path / "out", "--camera", "ego_view", "--quiet")
    assert m["config"]["camera"] == PRESENT and m["totals"]["episodes"] == 3
    assert LeRobotEpisodes(groot, camera="images.ego_view").camera == PRESENT


def test_a_metadata_only_copy_names_the_missing_data(tmp_path: Path) -> None:
    from lerobot_fixtures import build_v3

    full = build_v3(tmp_path / "full", [{"length": 4, "task": RED}] * 2)
    root = tmp_path / "meta_only"
    shutil.copytree(full / "meta", root / "meta")
    one_line_error(ingest("--root", str(root), "--out", str(tmp_path / "o")),
                   f"{root}: no data/ directory, only the metadata: the episodes' data files (e.g. "
                   "data/chunk-000/file-000.parquet) are missing; download data/ and videos/ too")


@pytest.mark.parametrize("any_true", [False, True])
def test_undeclared_next_success(tmp_path: Path, any_true: bool) -> None:
    """next.success in the data but not in info.json's features: not part of the dataset's schema, so ignored
    (every episode a success), whether it is all False (a recorder's placeholder) or true somewhere. Said
    before the run, in the summary and in the card, with how many episodes it would have made failures."""
    from lerobot_fixtures import build_v2

    def flags(e: int, n: int) -> list[bool]:
        return [any_true and e != 1 and t == n - 1 for t in range(n)]

    root = build_v2(tmp_path / "ds", [{"length": 5, "task": RED}] * 3, extra_columns={"next.success": flags})
    res, m = _ingest_ok(root, tmp_path / "out")
    never = 1 if any_true else 3
    note = ("per-frame next.success is in the data files but not declared in meta/info.json: ignored, so every "
            f"episode counts as a success ({never} of 3 episodes never reach next.success=True; declare it in "
            "info.json's features to use it as failure labels)")
    assert (m["totals"]["successes"], m["totals"]["failures"]) == (3, 0)
    lines = res.output.splitlines()
    assert f"warning: ds: {note}" in lines and f"note: lerobot/ds: {note}" in lines, res.output
    assert m["sources"]["lerobot/ds"]["notes"] == [note]
    assert note in (tmp_path / "out/README.md").read_text()
    # declared, the same column decides: the episode that never reaches True is a failure
    _edit = json.loads((root / "meta/info.json").read_text())
    _edit["features"]["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    (root / "meta/info.json").write_text(json.dumps(_edit))
    _, m = _ingest_ok(root, tmp_path / "declared", "--quiet")
    assert (m["totals"]["successes"], m["totals"]["failures"]) == ((2, 1) if any_true else (0, 3))


def test_a_long_gop_h264_video_is_decoded_once_for_sparse_frames(tmp_path: Path) -> None:
    """H.264 as ffmpeg writes it has one keyframe per 250 frames. Reading every 3rd frame used to seek (to
    the keyframe already passed) for every frame: 10,590 frames decoded for these 100; now each frame of
    the file is decoded once (item 8: 0.5 episodes/s for an H.264 set against 2.3 for an AV1 one)."""
    from vlcdata.formats.lerobot.video import VideoFile

    class Counting(VideoFile):
        decoded = 0

        def _next(self):
            frame = super()._next()
            Counting.decoded += frame is not None
            return frame

    import av

    path = tmp_path / "long_gop.mp4"
    with av.open(str(path), "w", format="mp4") as out:  # ffmpeg's libx264 defaults: g=250, B-frames
        stream = out.add_stream("libx264", rate=30)
        stream.width = stream.height = 32
        stream.pix_fmt, stream.options = "yuv420p", {"g": "250", "sc_threshold": "0", "preset": "fast"}
        for t in range(300):
            frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 20 + t // 2, np.uint8), format="rgb24")
            frame.pts = t
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    with av.open(str(path)) as c:
        assert [i for i, pk in enumerate(c.demux(c.streams.video[0])) if pk.is_keyframe][:2] == [0, 250]
    vf = Counting(path)
    positions = list(range(0, 300, 3))
    frames = vf.frames_at([p / 30 for p in positions])
    assert np.abs(frames.reshape(len(positions), -1).mean(1) - [20 + p // 2 for p in positions]).max() < 4
    assert Counting.decoded <= 300, Counting.decoded  # was 1000+: a re-decode from frame 0 at every seek
