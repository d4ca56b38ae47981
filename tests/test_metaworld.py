"""Meta-World generator: real simulator, real renderer, small counts and small frames."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import metaworld
import numpy as np
import pytest
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.core.fsutil import sha256_file
from vlcdata.core.sampling import storage_indices
from vlcdata.formats.webdataset.reader import iter_stored
from vlcdata.sim import metaworld as sim
from vlcdata.sources import metaworld as mw

TASKS = "reach-v3,button-press-topdown-v3"
ARGS = ["generate", "metaworld", "--tasks", TASKS, "--successes", "3", "--failures", "2", "--frames", "8",
        "--resolution", "64", "--val-fraction", "0.34", "--seed", "7", "--quiet"]


def _run(args: list[str]):
    return CliRunner().invoke(app, args, catch_exceptions=False)


def _shards(directory: Path) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in sorted(directory.glob("*.tar"))}


def _episodes(directory: Path) -> list:
    return [ep for tar in sorted(directory.glob("*.tar")) for ep in iter_stored(tar)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mw") / "ds"
    result = _run([*ARGS, "--workers", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_seeded_task_is_mt1_task() -> None:
    """The generator's fast seeding builds exactly MT1(task, seed).train_tasks[0], on a reused env."""
    env = None
    for task, seed in (("reach-v3", 3), ("assembly-v3", 11), ("door-open-v3", 123456)):
        ref = pickle.loads(metaworld.MT1(task, seed=seed).train_tasks[0].data)
        env = metaworld.env_dict.ALL_V3_ENVIRONMENTS[task]()
        env.set_task(sim.seeded_task(env, task, 99))  # an env that already ran another configuration
        env.reset()
        ours = pickle.loads(sim.seeded_task(env, task, seed).data)
        assert np.array_equal(ours["rand_vec"], ref["rand_vec"])
        assert ours["partially_observable"] == ref["partially_observable"]
    # and an env seeded that way starts in the same physics state as make_env's
    env.set_task(sim.seeded_task(env, "door-open-v3", 123456))
    env.reset()
    fresh = sim.make_env("door-open-v3", 123456)
    fresh.reset()
    assert np.array_equal(sim.physics_state(env), sim.physics_state(fresh))


@pytest.mark.numerics
def test_restored_states_render_like_direct_renders() -> None:
    """Rendering a saved state later equals rendering the live env at that step; none are black."""
    env = sim.make_env("reach-v3", 5)
    policy = sim.expert_policy("reach-v3")
    obs, _ = env.reset()
    direct, states = [], []
    with sim.FrameRenderer(env, size=64) as renderer:
        for t in range(30):
            if t % 10 == 0:
                direct.append(renderer.render())
                states.append(sim.physics_state(env))
            obs, *_ = env.step(policy.get_action(obs))
    # the seed's configuration lives partly in the model (goal sites, object bodies): restore into an env with
    # the same seed, and into the very env after it ran on
    other = sim.make_env("reach-v3", 5)
    other.reset()
    with sim.FrameRenderer(env, size=64) as renderer:
        assert all(np.array_equal(a, renderer.render_state(s)) for a, s in zip(direct, states, strict=True))
    with sim.FrameRenderer(other, size=64) as renderer:
        restored = [renderer.render_state(s) for s in states]
        full = sim.FrameRenderer(other, size=64, full_quality=True).render_state(states[0])
    for a, b in zip(direct, restored, strict=True):
        assert a.shape == (64, 64, 3) and a.dtype == np.uint8 and a.any()
        assert np.array_equal(a, b)
    assert not np.array_equal(direct[1], direct[2])  # the arm moved
    assert full.any() and not np.array_equal(full, direct[0])  # multisampling/shadows change pixels
    # corner camera upright: the table (lower half) is brighter than the back wall/ceiling? check sky is on top:
    # the wooden table top is reddish-brown; it must lie mostly in the lower half of an upright image.
    red = (direct[0][..., 0].astype(int) - direct[0][..., 2]) > 40
    assert red[32:].sum() > red[:32].sum()


def test_stored_episodes_match_the_simulator(dataset: Path) -> None:
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["totals"]["episodes"] == 10 and manifest["totals"]["successes"] == 6
    assert set(manifest["by_split"]) == {"train", "val"}
    episodes = _episodes(dataset)
    assert len(episodes) == 10 and len({e.key for e in episodes}) == 10
    for ep in episodes:
        m = ep.meta
        assert m["num_frames"] == 8 and m["frame_steps"] == storage_indices(m["num_steps"], 8).tolist()
        frames = ep.frames()
        assert frames.shape == (8, 64, 64, 3) and all(f.any() for f in frames)
        flags = m["extra"]["success_at_frames"]
        if m["success"]:
            assert m["caption"] == sim.caption(m["task"]) and flags[-1] == 1
            assert m["extra"]["success_step"] <= m["num_steps"] - 1 <= m["extra"]["success_step"] + 5
        else:
            assert m["caption"] is None and not any(flags) and m["num_steps"] == 201
    # re-simulate one success and one failure from their recorded seeds, through the public MT1 recipe
    for ep in (next(e for e in episodes if e.meta["success"]), next(e for e in episodes if not e.meta["success"])):
        m = ep.meta
        kind = m["extra"]["kind"]
        seed, rng = mw.draw_seeds(7, m["task"], kind, m["extra"]["slot"], m["extra"]["attempt"])
        assert seed == m["extra"]["seed"]
        env = sim.make_env(m["task"], seed)
        policy = sim.expert_policy(m["task"])
        obs, _ = env.reset()
        flags, states, observations, actions = [0], [sim.physics_state(env)], [obs], []
        for t in range(m["num_steps"]):
            action = policy.get_action(obs)
            explore, random_action = rng.random(), rng.uniform(-1, 1, size=4)
            if explore < m["extra"]["noise"]:
                action = random_action
            actions.append(action)
            if t == m["num_steps"] - 1:
                break  # the last state's action (what the expert does there) is recorded, not applied
            obs, _, _, _, info = env.step(action)
            flags.append(int(info["success"]))
            states.append(sim.physics_state(env))
            observations.append(obs)
        assert [flags[s] for s in m["frame_steps"]] == m["extra"]["success_at_frames"]
        # the action taken at each stored step and the observation there (the state), float32
        want = np.clip(np.asarray([actions[s] for s in m["frame_steps"]]), -1, 1).astype(np.float32)
        assert np.array_equal(np.asarray(m["action"], np.float32), want)
        assert np.array_equal(np.asarray(m["state"], np.float32),
                              np.asarray([observations[s] for s in m["frame_steps"]], np.float32))
        assert max(flags) == int(m["success"])
        with sim.FrameRenderer(env, size=64) as renderer:
            last = renderer.render_state(states[-1]).astype(int)
        assert np.abs(last - ep.frames([7])[0].astype(int)).mean() < 3  # same image up to JPEG


@pytest.mark.numerics
def test_same_arguments_give_identical_shards_inline(dataset: Path, tmp_path: Path) -> None:
    """Inline (one process, task switches through one GL context) equals a 2-worker pool, byte for byte."""
    out = tmp_path / "again"
    assert _run([*ARGS, "--workers", "0", "--out", str(out)]).exit_code == 0
    assert _shards(out) == _shards(dataset) and len(_shards(out)) >= 4


def test_ray_engine_gives_the_same_shards(dataset: Path, tmp_path: Path) -> None:
    """The same work units on a local Ray instance (one render context per Ray worker process)."""
    ray = pytest.importorskip("ray", reason="needs the ray extra: pip install '.[ray]'")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        res = _run([*ARGS, "--engine", "ray", "--out", str(out)])
        assert res.exit_code == 0, res.output
    finally:
        ray.shutdown()
    assert _shards(out) == _shards(dataset)


def test_killed_run_resumes_to_the_same_dataset(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vlcdata.cli", *ARGS, "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    done = out / ".vlcdata" / "done"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(done.glob("*.json")) if done.is_dir() else []) < 1:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = len(list(done.glob("*.json")))
    assert 1 <= finished < 4, "kill landed after the run finished; nothing to resume"
    assert not (out / "manifest.json").exists()
    assert _run([*ARGS, "--workers", "1", "--out", str(out)]).exit_code == 0
    assert _shards(out) == _shards(dataset)
    assert json.loads((out / "manifest.json").read_text())["shards"] == \
        json.loads((dataset / "manifest.json").read_text())["shards"]
    assert not [p for p in out.rglob("*") if p.name.startswith(".tmp-")]


@pytest.mark.parametrize("damage", ["corrupt", "truncate"])
def test_validate_catches_damaged_shards(dataset: Path, tmp_path: Path, damage: str) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    assert _run(["validate", str(copy), "--quiet"]).exit_code == 0
    shard = sorted(copy.glob("train-*.tar"))[0]
    data = bytearray(shard.read_bytes())
    if damage == "corrupt":
        data[len(data) // 2] ^= 0xFF
    else:
        data = data[: len(data) // 2]
    shard.write_bytes(bytes(data))
    result = _run(["validate", str(copy), "--quiet"])
    assert result.exit_code == 1 and shard.name in result.output


def test_unreachable_failures_are_reported_not_faked(tmp_path: Path) -> None:
    """With noise 0 the 'failure' runs are expert runs that succeed: none may be stored as a failure."""
    out = tmp_path / "capped"
    result = _run(["generate", "metaworld", "--tasks", "reach-v3", "--successes", "1", "--failures", "1",
                   "--noise", "0", "--max-draws", "2", "--frames", "4", "--resolution", "32", "--workers", "0",
                   "--quiet", "--out", str(out)])
    assert result.exit_code == 0
    assert "warning: reach-v3: 0 of 1 failure episodes" in result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["failures"] == 0 and manifest["totals"]["successes"] == 1
    assert manifest["rejected"][0]["item"] == "reach-v3/failure/slot0"
    assert "2 seed draws" in manifest["rejected"][0]["reason"]


def test_split_name_puts_everything_in_one_split(tmp_path: Path) -> None:
    out = tmp_path / "mw-test"
    result = _run(["generate", "metaworld", "--tasks", "reach", "--successes", "1", "--failures", "0",
                   "--frames", "4", "--resolution", "32", "--split-name", "test", "--workers", "0", "--quiet",
                   "--out", str(out)])
    assert result.exit_code == 0
    assert [p.name for p in out.glob("*.tar")] == ["test-000000.tar"]


@pytest.mark.parametrize("extra, message", [
    (["--tasks", "reach-v3,flying-v3"], "unknown Meta-World task(s): flying-v3"),
    (["--tasks", "reach-v3", "--successes", "-1"], "must be >= 0"),
    (["--tasks", "reach-v3", "--successes", "0", "--failures", "0"], "nothing to generate"),
    (["--split", "mw7"], "unknown --split"),
    (["--tasks", "reach-v3", "--noise", "1.5"], "--noise"),
    (["--tasks", "reach-v3", "--camera", "nowhere"], "unknown --camera"),
])
def test_bad_arguments_exit_2_and_write_nothing(tmp_path: Path, extra: list[str], message: str) -> None:
    out = tmp_path / "never"
    result = _run(["generate", "metaworld", *extra, "--out", str(out)])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]
    assert not out.exists()


def test_out_holding_another_dataset_is_refused(dataset: Path) -> None:
    before = _shards(dataset)
    result = _run(["generate", "metaworld", "--tasks", "reach-v3", "--successes", "1", "--failures", "0",
                   "--quiet", "--out", str(dataset)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines()[-1].startswith("error: ") and "different dataset" in result.output
    assert _shards(dataset) == before and (dataset / "manifest.json").is_file()


def test_unwritable_out_is_refused(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    result = _run(["generate", "metaworld", "--tasks", "reach-v3", "--successes", "1", "--failures", "0",
                   "--quiet", "--out", str(blocker / "ds")])
    assert result.exit_code == 2 and result.output.startswith("error: ")
    assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_scene_seeds_are_one_function_and_generated_scenes_did_not_move() -> None:
    """The generator and the evaluators draw scene seeds through `sim.scene_seed`, one stream per purpose.
    The generator's values are the ones datasets were generated with before the simulator moved."""
    from vlcmodel.eval.envs import SceneEnv

    assert mw.draw_seeds(0, "reach-v3", "success", 0, 0)[0] == 1461671595
    assert mw.draw_seeds(7, "push-v3", "failure", 3, 2)[0] == 3343094423
    assert sim.scene_seed(7, "push-v3", sim.SceneStream.FAILURE, 3, 2) == 3343094423
    assert mw.slot_splits(0, "reach-v3", "success", 10, 0.3, None) == \
        ["val", "train", "train", "train", "train", "train", "train", "val", "val", "train"]
    env = SceneEnv("reach-v3", 5)
    assert [env.scene_seed(k) for k in range(3)] == [sim.scene_seed(5, "reach-v3", sim.SceneStream.RL, k)
                                                     for k in range(3)]
    streams = {s: {sim.scene_seed(0, "reach-v3", s, k) for k in range(50)} for s in sim.SceneStream}
    assert all(len(v) == 50 for v in streams.values())  # 50 distinct scenes per stream ...
    assert len(set().union(*streams.values())) == 50 * len(streams)  # ... and no scene shared between purposes


def test_task_catalog_splits_and_experts() -> None:
    every = sim.resolve_tasks("all", None)
    assert len(every) == 50 and every == sorted(metaworld.env_dict.ALL_V3_ENVIRONMENTS)
    mw10 = sim.resolve_tasks(None, "mw10")
    assert mw10 == every[::5] and mw10[0] == "assembly-v3" and mw10[-1] == "stick-push-v3"
    assert sorted(sim.resolve_tasks(None, "mw40") + mw10) == every
    assert all(sim.expert_policy(t) is not None and sim.caption(t) for t in every)
    assert sim.resolve_tasks("reach, push-v3,reach-v3", None) == ["reach-v3", "push-v3"]


def test_renderers_share_one_context_safely() -> None:
    """Two renderers in one process render their own env; freeing one does not blacken a newer one."""
    import gc

    a, b = sim.make_env("reach-v3", 1), sim.make_env("door-open-v3", 1)
    a.reset()
    b.reset()
    ra, rb = sim.FrameRenderer(a, size=32), sim.FrameRenderer(b, size=32)
    img_a, img_b = ra.render(), rb.render()
    assert img_a.any() and img_b.any() and not np.array_equal(img_a, img_b)
    del ra
    gc.collect()
    rc = sim.FrameRenderer(a, size=32)
    assert np.array_equal(rc.render(), img_a) and np.array_equal(rb.render(), img_b)
    rb.close()
    assert np.array_equal(rc.render(), img_a)


@pytest.mark.slow
def test_every_task_generates_and_validates(tmp_path: Path) -> None:
    """All 50 tasks: an expert success and a noisy failure each, none rejected, the dataset validates."""
    out = tmp_path / "mw50"
    result = _run(["generate", "metaworld", "--tasks", "all", "--successes", "1", "--failures", "1", "--frames", "8",
                   "--resolution", "32", "--workers", "2", "--quiet", "--out", str(out)])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["successes"] == 50 and manifest["totals"]["failures"] == 50
    assert not manifest["rejected"]
    assert _run(["validate", str(out), "--quiet"]).exit_code == 0
