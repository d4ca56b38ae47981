"""`vlcdata ingest vlmbench` on VLMbench-layout folders generated here, and the restricted unpickler."""

from __future__ import annotations

import io
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner
from vlmbench_fixture import (
    CAMERA_BLUE,
    EpisodeSpec,
    Evil,
    VariationSpec,
    build_layout,
    default_layout,
    demo_bytes,
    instruction_for,
    write_episode,
)

from vlcdata.cli import app
from vlcdata.core.errors import DataError
from vlcdata.core.frames import to_square
from vlcdata.dataset.manifest import read_manifest
from vlcdata.dataset.validate import validate_dataset
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.sources.vlmbench.safe_pickle import Demo, UnsafePickleError, load_demo, loads_restricted
from vlcdata.sources.vlmbench.stand_ins import Observation

RES = 16
K = 6


def ingest(root: Path, out: Path, *extra: str, workers: int = 0):
    args = ["ingest", "vlmbench", "--root", str(root), "--out", str(out), "--frames", str(K),
            "--resolution", str(RES), "--workers", str(workers), "--quiet", *extra]
    return CliRunner().invoke(app, args)


def stored(out: Path) -> dict[str, tuple[dict, np.ndarray]]:
    """key -> (metadata, decoded frames) over every shard of a dataset."""
    eps = {}
    for shard in read_manifest(out)["shards"]:
        for ep in iter_stored(out / shard["file"]):
            eps[ep.key] = (ep.meta, ep.frames())
    return eps


def code_and_steps(frames: np.ndarray) -> tuple[list[int], list[int], list[str]]:
    """Recover (episode code, step, camera) per frame from the fixture's colour encoding."""
    mean = frames.reshape(len(frames), -1, 3).mean(axis=1)
    cams = [min(CAMERA_BLUE, key=lambda c: abs(CAMERA_BLUE[c] - b)) for b in mean[:, 2]]
    return [round(r / 10) for r in mean[:, 0]], [round((g - 4) / 8) for g in mean[:, 1]], cams


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The default layout ingested once (inline): (root, out, result)."""
    base = tmp_path_factory.mktemp("vlmbench")
    root = build_layout(base / "root", default_layout())
    out = base / "out"
    res = ingest(root, out)
    assert res.exit_code == 0, res.output
    return root, out, res


def test_captions_splits_and_counts(dataset):
    root, out, res = dataset
    assert "11 episodes (7 successes, 4 failures)" in res.output
    eps = stored(out)
    assert len(eps) == 11
    by_code = {code_and_steps(f)[0][0]: m for m, f in eps.values()}
    assert sorted(by_code) == list(range(1, 12))
    for code in (1, 2, 4, 5, 7, 10, 11):
        m = by_code[code]
        assert m["success"] is True and m["caption"] == instruction_for(code)
        assert m["extra"]["instructions"][1] == f"Grasp object {code}."
    assert by_code[1]["key"] == "vlmbench_pick_cube_color_train_variation0-episode0"
    assert by_code[5]["split"] == "val" and by_code[7]["split"] == "test" and by_code[4]["split"] == "train"
    assert by_code[4]["task"] == "pick_cube_shape"  # pickled under rlbench.* names: read too
    m = read_manifest(out)
    assert m["by_split"]["train"]["episodes"] == 4 and m["by_split"]["val"]["episodes"] == 2
    assert m["by_task"]["pick_cube_size"] == {"episodes": 5, "successes": 3, "failures": 2, "captioned": 3,
                                              "frames": 5 * K}
    assert m["sources"]["vlmbench"]["bibtex_key"] == "zheng2022vlmbench"
    assert m["rejected"] == []
    assert "pick_cube_size" in (out / "README.md").read_text()
    assert validate_dataset(out, quiet=True) == []


def test_failures_are_uncaptioned_negatives(dataset):
    _, out, _ = dataset
    fails = {m["key"]: m for m, _ in stored(out).values() if not m["success"]}
    assert sorted(fails) == [
        "vlmbench_pick_cube_color_train_variation0-fail0", "vlmbench_pick_cube_color_val_variation0-fail0",
        "vlmbench_pick_cube_size_test_variation0-fail0", "vlmbench_pick_cube_size_test_variation0-fail1"]
    for m in fails.values():
        assert m["caption"] is None and m["extra"]["fail_case"] is True
        assert m["extra"]["instruction"].startswith("Pick up the object number")
    assert read_manifest(out)["totals"]["captioned"] == 7


def test_frames_in_numeric_order_at_stored_steps(dataset):
    _, out, _ = dataset
    meta, frames = stored(out)["vlmbench_pick_cube_color_train_variation0-episode0"]  # 12 frames: 0..11
    assert frames.shape == (K, RES, RES, 3)
    assert meta["num_steps"] == 12 and meta["frame_steps"] == [0, 2, 4, 7, 9, 11]
    codes, steps, cams = code_and_steps(frames)
    assert codes == [1] * K and steps == [0, 2, 4, 7, 9, 11]  # 10.png, 11.png after 9.png, not after 1.png
    assert cams == ["front"] * K and meta["camera"] == "front"


def test_groups_are_variations(dataset):
    _, out, _ = dataset
    eps = [m for m, _ in stored(out).values()]
    groups: dict[str, list[dict]] = {}
    for m in eps:
        groups.setdefault(m["group"], []).append(m)
    assert len(groups) == 5 == read_manifest(out)["totals"]["groups"]
    test_group = groups["vlmbench_pick_cube_size_test_variation0"]
    assert sorted(m["success"] for m in test_group) == [False, False, True]
    assert len({m["extra"]["init_seed"] for m in test_group}) == 1  # same scene init: same RNG state
    other = groups["vlmbench_pick_cube_size_test_variation1"]
    assert len({m["extra"]["init_seed"] for m in other}) == 2


def test_camera_choice_and_user_errors(tmp_path):
    root = build_layout(tmp_path / "root", default_layout()[:1])
    res = ingest(root, tmp_path / "wrist", "--camera", "wrist")
    assert res.exit_code == 0, res.output
    cams = {c for m, f in stored(tmp_path / "wrist").values() for c in code_and_steps(f)[2]}
    assert cams == {"wrist"}
    for args, message in [
        (["--camera", "overhead"], "no episode has a overhead_rgb folder (episodes have: front, wrist)"),
        (["--camera", "back"], "unknown --camera 'back'"),
        (["--splits", "holdout"], "unknown split 'holdout'"),
        (["--splits", "test"], "has no folder for split 'test'"),
        (["--format", "parquet"], "unknown --format"),
    ]:
        res = ingest(root, tmp_path / "never", *args)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, res.output
    (tmp_path / "flat").mkdir()
    (tmp_path / "flat" / "0.png").write_bytes(b"")
    res = ingest(tmp_path / "flat", tmp_path / "never")
    assert res.exit_code == 2 and "no VLMbench layout" in res.output
    assert not (tmp_path / "never").exists()


def test_split_selection(tmp_path):
    layout = default_layout() + [VariationSpec("test_unseen", "pick_cube_size", 0, successes=[EpisodeSpec(12)])]
    root = build_layout(tmp_path / "root", layout)
    res = ingest(root, tmp_path / "test", "--splits", "test")
    assert res.exit_code == 0, res.output
    keys = sorted(m["key"] for m, _ in stored(tmp_path / "test").values())
    assert len(keys) == 6 and all("_test_" in k for k in keys)
    assert "vlmbench_pick_cube_size_test_unseen-variation0-episode0" in keys  # no clash with test/variation0


def test_bad_episodes_are_rejected_and_counted(tmp_path):
    root = build_layout(tmp_path / "root", default_layout())
    var = root / "train" / "pick_cube_color" / "variation0"
    shutil.rmtree(var / "episodes" / "episode1" / "front_rgb")  # missing camera folder
    png = var / "fail_cases" / "episode0" / "front_rgb" / "7.png"  # a stored step (last of 8)
    png.write_bytes(png.read_bytes()[: len(png.read_bytes()) // 2])  # truncated PNG
    marker = tmp_path / "pwned"
    evil_ep = root / "test" / "pick_cube_size" / "variation1" / "episodes" / "episode1" / "low_dim_obs.pkl"
    evil_ep.write_bytes(pickle.dumps(Evil(marker)))
    nested = root / "valid" / "pick_cube_color" / "variation0" / "fail_cases" / "episode0" / "low_dim_obs.pkl"
    nested.write_bytes(demo_bytes(num_obs=10, instructions=["x"], extra_misc=Evil(marker)))
    bad = {"train/pick_cube_color/variation0/episodes/episode1": "missing camera folder front_rgb/",
           "train/pick_cube_color/variation0/fail_cases/episode0": "7.png: undecodable PNG",
           "test/pick_cube_size/variation1/episodes/episode1": "refused global posix.system",
           "valid/pick_cube_color/variation0/fail_cases/episode0": "refused global posix.system"}

    res = ingest(root, tmp_path / "strict")  # 4 of 11 bad > --max-bad 0.25 (the default)
    assert res.exit_code == 1 and "4 of 11 items were bad" in res.output, res.output
    assert not (tmp_path / "strict" / "manifest.json").exists()

    res = ingest(root, tmp_path / "out", "--max-bad", "0.5")
    assert res.exit_code == 0, res.output
    assert not marker.exists(), "the malicious pickle's command ran"
    m = read_manifest(tmp_path / "out")
    assert m["totals"]["episodes"] == 7 and m["totals"]["rejected"] == 4
    rejected = {r["item"]: r["reason"] for r in m["rejected"]}
    assert sorted(rejected) == sorted(bad)
    for item, reason in bad.items():
        assert reason in rejected[item], (item, rejected[item])
    assert validate_dataset(tmp_path / "out", quiet=True) == []


def test_resume_reproduces_the_dataset(tmp_path):
    root = build_layout(tmp_path / "root", default_layout())
    out = tmp_path / "out"
    res = ingest(root, out, workers=2)  # spawn pool
    assert res.exit_code == 0, res.output
    first = read_manifest(out)
    sums = {s["file"]: s["sha256"] for s in first["shards"]}
    # interrupt: unit 2 (valid/.../variation0) never finished, and the run died before the manifest
    victim = [s for s in first["shards"] if s["split"] == "val"][0]
    (out / victim["file"]).unlink()
    (out / ".vlcdata" / "done" / "000002.json").unlink()
    (out / "manifest.json").unlink()
    res = ingest(root, out)  # inline rerun resumes
    assert res.exit_code == 0, res.output
    second = read_manifest(out)
    assert {s["file"]: s["sha256"] for s in second["shards"]} == sums
    assert second == first


def test_restricted_unpickler_reads_every_protocol_and_both_module_names():
    for flavor in ("amsolver", "rlbench"):
        for protocol in range(6):
            demo = loads_restricted(demo_bytes(num_obs=4, instructions=["Grasp the cyan object."], seed=3,
                                               flavor=flavor, protocol=protocol))
            assert isinstance(demo, Demo) and len(demo) == 4
            assert demo.high_level_instructions == ["Grasp the cyan object."]
            obs = demo.observations[2]
            assert isinstance(obs, Observation) and obs.joint_positions.shape == (7,)
            assert obs.gripper_pose.dtype == np.float32 and obs.misc["step"] == 2
            assert demo.random_seed[0] == "MT19937"
            np.testing.assert_array_equal(demo.random_seed[1], np.random.RandomState(3).get_state()[1])


def test_restricted_unpickler_reads_a_demo_rewritten_by_vlmbench_loader():
    """VLM_dataset re-pickles a Demo with its ObservationConfig (CameraConfig, noise models, RenderMode)."""
    for protocol in (2, 5):
        demo = loads_restricted(demo_bytes(num_obs=3, instructions=["Grasp the star."], with_config=True,
                                           protocol=protocol))
        cam = demo.observation_config.front_camera
        assert cam.render_mode._args == (2,) and cam.image_size == (360, 360) and len(demo) == 3


@pytest.mark.parametrize("payload", [
    "os.system", "subprocess.Popen", "builtins.eval", "builtins.getattr", "importlib.import_module",
])
def test_restricted_unpickler_refuses_other_globals(payload, tmp_path):
    module, name = payload.rsplit(".", 1)
    data = b"c" + module.encode() + b"\n" + name.encode() + b"\n(S'true'\ntR."  # protocol 0 GLOBAL + REDUCE
    with pytest.raises(UnsafePickleError, match=f"refused global {module}.{name}"):
        loads_restricted(data)
    marker = tmp_path / "ran"
    with pytest.raises(UnsafePickleError):
        loads_restricted(pickle.dumps([1, {"a": Evil(marker)}], protocol=2))
    assert not marker.exists()


def test_load_demo_rejects_garbage(tmp_path):
    p = tmp_path / "low_dim_obs.pkl"
    p.write_bytes(b"\x80\x05not a pickle")
    with pytest.raises(DataError, match="unreadable pickle"):
        load_demo(p)
    p.write_bytes(pickle.dumps({"not": "a demo"}))
    with pytest.raises(DataError, match="not an RLBench Demo"):
        load_demo(p)
    assert issubclass(UnsafePickleError, DataError)  # refused pickles are bad data, not crashes


def test_episode_without_instruction_or_with_mismatched_frames_is_rejected(tmp_path):
    root = tmp_path / "root"
    var = root / "train" / "pick_cube_color" / "variation0"
    write_episode(var / "episodes" / "episode0", EpisodeSpec(1, instructions=[]))
    write_episode(var / "episodes" / "episode1", EpisodeSpec(2))
    (var / "episodes" / "episode1" / "front_rgb" / "3.png").unlink()
    write_episode(var / "episodes" / "episode2", EpisodeSpec(3))
    res = ingest(root, tmp_path / "out", "--max-bad", "1")
    assert res.exit_code == 0, res.output
    reasons = [r["reason"] for r in read_manifest(tmp_path / "out")["rejected"]]
    assert reasons == ["low_dim_obs.pkl has no high_level_instructions", "front_rgb/ is missing frame 3.png"]


def test_resize_keeps_aspect_by_centre_crop():
    img = np.zeros((40, 60, 3), dtype=np.uint8)
    img[:, 10:50] = 255  # the central 40x40 square is white, the sides black
    out = to_square(Image.fromarray(img), 16)
    assert out.shape == (16, 16, 3) and out.min() >= 250
    buf = io.BytesIO()
    Image.fromarray(img).convert("L").save(buf, format="PNG")
    assert to_square(Image.open(buf), 8).shape == (8, 8, 3)  # greyscale PNG -> RGB


def test_help_has_examples():
    res = CliRunner().invoke(app, ["ingest", "vlmbench", "--help"])
    assert res.exit_code == 0 and "Examples" in res.output and "--camera" in res.output


def test_killed_run_resumes_to_the_same_shards(tmp_path):
    """SIGKILL a real `vlcdata` process after its first unit; the rerun completes the identical dataset."""
    layout = [VariationSpec("train", "pick_cube_color", v, successes=[EpisodeSpec(v * 3 + 1, num_frames=40),
                                                                      EpisodeSpec(v * 3 + 2, num_frames=40)],
                            failures=[EpisodeSpec(v * 3 + 3, num_frames=40)]) for v in range(8)]
    root = build_layout(tmp_path / "root", layout)
    args = ["--root", str(root), "--frames", "24", "--resolution", "64", "--workers", "0", "--quiet"]
    cmd = [sys.executable, "-m", "vlcdata.cli", "ingest", "vlmbench", *args]
    out = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first_done = out / ".vlcdata" / "done" / "000000.json"
    deadline = time.monotonic() + 60
    while not first_done.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    if (out / "manifest.json").exists():
        pytest.skip("the run finished before it could be killed")
    assert len(list((out / ".vlcdata" / "done").glob("*.json"))) < 8
    resumed = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    clean = subprocess.run([*cmd, "--out", str(tmp_path / "clean")], capture_output=True, text=True)
    assert clean.returncode == 0, clean.stderr
    a, b = read_manifest(out), read_manifest(tmp_path / "clean")
    assert [(s["file"], s["sha256"]) for s in a["shards"]] == [(s["file"], s["sha256"]) for s in b["shards"]]
    assert a["totals"] == b["totals"] and a["totals"]["episodes"] == 24
    assert not list(out.rglob(".tmp-*"))
