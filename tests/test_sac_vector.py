"""SAC with N envs stepped together: block buffer writes, the update schedule, the graph path, vector runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vlcmodel.eval.sac.agent import GraphedUpdate, SACAgent, SACConfig
from vlcmodel.eval.sac.run import ReplayBuffer, RunConfig, read_metrics, train_run, updates_due


def _transitions(k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(k, 5)), rng.uniform(-1, 1, (k, 2)).astype(np.float32), rng.normal(size=k),
            rng.normal(size=(k, 5)), rng.random(k) < 0.3)


@pytest.mark.numerics
def test_replay_buffer_block_writes_equal_single_adds_and_wrap():
    one, block = ReplayBuffer(7, 5, 2, initial=2), ReplayBuffer(7, 5, 2, initial=2)
    for chunk in range(4):  # 12 transitions in blocks of 3 into 7 rows: the ring wraps inside a block
        obs, act, rew, nxt, done = _transitions(3, seed=chunk)
        block.add_batch(obs, act, rew, nxt, done)
        for i in range(3):
            one.add(obs[i], act[i], float(rew[i]), nxt[i], bool(done[i]))
    assert torch.equal(one.data, block.data) and (one.pos, one.size) == (block.pos, block.size) == (5, 7)
    obs, act, rew, nxt, done = _transitions(3, seed=3)
    row = block.data[3]  # transition 10 (the second of the last block) wrapped round to row 10 % 7 = 3
    np.testing.assert_array_equal(row[:5].numpy(), obs[1].astype(np.float32))
    assert row[7].item() == np.float32(rew[1]) and row[-1].item() == float(done[1])


def test_updates_due_schedule():
    cfg = SACConfig(learning_starts=10)
    # the single-env loop: an update after every step past learning_starts (steps 11, 12, ... -> 12, 13 transitions)
    assert [updates_due(t, cfg) for t in (10, 11, 12, 13, 20)] == [0, 0, 1, 2, 9]
    half = SACConfig(learning_starts=10, updates_per_step=0.25)  # 4 envs, one update per vector step
    assert [updates_due(t, half) for t in (12, 16, 20, 24)] == [0, 1, 2, 3]


def _agent(seed: int, **kw) -> SACAgent:
    torch.manual_seed(seed)
    return SACAgent(5, 2, -np.ones(2), np.ones(2), SACConfig(hidden=32, batch_size=16, **kw))


@pytest.mark.numerics
def test_graph_path_without_capture_equals_eager_bit_for_bit(one_thread):
    """The CUDA-graph runner's path (static inputs, one recorded update per kind, stats of the kind replayed),
    run without CUDA: after eager warm-up and 'replays' of both kinds, every tensor equals the eager agent's."""
    eager, graphed = _agent(0), _agent(0)
    graphed._graphed = GraphedUpdate(graphed, capture=False, warmup=2)
    buf = ReplayBuffer(64, 5, 2)
    buf.add_batch(*_transitions(64, seed=1))
    for step in range(1, 12):
        batch = buf.sample(16, generator=torch.Generator().manual_seed(step))
        for agent in (eager, graphed):
            torch.manual_seed(100 + step)
            agent.update(*batch, global_step=step)
        assert {k: v.item() if v.numel() == 1 else v.tolist() for k, v in eager.last_stats.items()} == \
               {k: v.item() if v.numel() == 1 else v.tolist() for k, v in graphed.last_stats.items()}
    assert set(graphed._graphed.graphs) == {(True, True), (False, True)}
    a, b = eager.state_tensors(), graphed.state_tensors()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_graph_mode_needs_cuda():
    with pytest.raises(ValueError, match="CUDA"):
        _agent(0, update_mode="graph")
    with pytest.raises(ValueError, match="update_mode"):
        _agent(0, update_mode="fast")


@pytest.mark.gpu
def test_graph_update_on_cuda_matches_eager():
    """Captured CUDA graphs (capturable fused Adam, graph-safe RNG) train like the eager update on the GPU."""
    torch.manual_seed(0)
    cfg = dict(hidden=64, batch_size=32)
    eager = SACAgent(5, 2, -np.ones(2), np.ones(2), SACConfig(**cfg), "cuda")
    torch.manual_seed(0)
    graphed = SACAgent(5, 2, -np.ones(2), np.ones(2), SACConfig(update_mode="graph", **cfg), "cuda")
    buf = ReplayBuffer(256, 5, 2, "cuda")
    buf.add_batch(*_transitions(256, seed=1))
    for step in range(1, 31):
        batch = buf.sample(32, generator=None)
        for agent in (eager, graphed):
            torch.manual_seed(step)
            agent.update(*batch, global_step=step)
    torch.cuda.synchronize()
    assert len(graphed._graphed.graphs) == 2
    a, b = eager.state_tensors(), graphed.state_tensors()
    for k in a:
        torch.testing.assert_close(b[k].float(), a[k].float(), rtol=1e-3, atol=1e-4, msg=k)
    assert graphed.last_stats["q_loss"].item() == pytest.approx(eager.last_stats["q_loss"].item(), rel=1e-3)


@pytest.mark.gpu
def test_replay_buffer_on_cuda_equals_cpu():
    cpu, gpu = ReplayBuffer(7, 5, 2, initial=2), ReplayBuffer(7, 5, 2, "cuda", initial=2)
    for chunk in range(4):
        t = _transitions(3, seed=chunk)
        cpu.add_batch(*t)
        gpu.add_batch(*t)
    assert torch.equal(gpu.data.cpu(), cpu.data)


def _critic(tmp_path):
    from vlcmodel.model.checkpoint import build_critic, save_critic

    critic = build_critic("tiny", image_size=32)
    torch.nn.init.normal_(critic.head.weight, std=1.0)
    save_critic(critic, tmp_path / "critic")
    return str(tmp_path / "critic")


def _cfg(**kw) -> RunConfig:
    base = dict(task="reach-v3", reward="vlc", seed=0, steps=200, episode_steps=100, eval_every=150, eval_episodes=2,
                checkpoint_every=100, resolution=32, num_envs=2, sac=SACConfig(batch_size=32, learning_starts=100))
    base.update(kw)
    return RunConfig(**base)


def test_two_envs_vlc_run_and_resume(tmp_path, one_thread):
    critic = _critic(tmp_path)
    evals = train_run(_cfg(critic=critic), tmp_path / "out", torch.device("cpu"))
    assert [e["step"] for e in evals] == [150, 200]
    run = tmp_path / "out" / "vlc" / "seed0"
    buf = np.load(run / "checkpoint" / "buffer.npy")
    assert buf.shape == (200, 2 * 39 + 4 + 2)
    o = 39 + 4
    assert buf[0, o] == 0.0 and buf[1, o] == 0.0 and np.abs(buf[2:, o]).sum() > 0  # each env's r_1 = 0
    # rows alternate env 0, env 1: each env's next_obs is the obs of its next row
    np.testing.assert_array_equal(buf[:-2, o + 1:o + 40], buf[2:, :39])
    assert not np.array_equal(buf[0, :39], buf[1, :39])  # two scenes
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    assert state["normalizer"]["count"] == [100.0001, 100.0001] and state["episodes"] == 2
    assert state["normalizer"]["var"][0] != state["normalizer"]["var"][1]
    assert state["config"]["num_envs"] == 2
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl")] == [200]
    more = train_run(_cfg(critic=critic, steps=400), tmp_path / "out", torch.device("cpu"))  # one more episode each
    assert [e["step"] for e in more] == [150, 200, 300, 400]
    np.testing.assert_array_equal(np.load(run / "checkpoint" / "buffer.npy")[:200], buf)
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    assert state["normalizer"]["count"] == [200.0001, 200.0001] and state["step"] == 400
    from vlcdata.core.errors import UserError

    with pytest.raises(UserError, match="other settings"):
        train_run(_cfg(critic=critic, steps=800, num_envs=4), tmp_path / "out", torch.device("cpu"))


@pytest.mark.numerics
def test_async_envs_step_like_in_process(tmp_path, one_thread):
    """`--async-envs` (gymnasium AsyncVectorEnv, one process per env) gives the same observations and rewards."""
    from vlcmodel.eval.sac.envs import TrainEnvs

    critic = _critic(tmp_path)
    out = {}
    for async_envs in (False, True):
        with TrainEnvs(_cfg(critic=critic, episode_steps=8, async_envs=async_envs), np.random.default_rng(0),
                       torch.device("cpu")) as envs:
            rng = np.random.default_rng(1)
            steps = [envs.reset()]
            for t in range(12):
                obs, rewards, _term, truncated, _succ = envs.step(rng.uniform(-1, 1, (2, 4)).astype(np.float32))
                steps += [obs, rewards]
                if truncated.all():
                    steps.append(envs.reset())
                if t == 9:
                    steps.append(envs.reset(np.array([1])))  # one env alone
            out[async_envs] = steps
    assert len(out[False]) == len(out[True])
    for a, b in zip(out[False], out[True], strict=True):
        np.testing.assert_array_equal(a, b)


def test_cli_rejects_bad_vector_settings(tmp_path):
    from vlcmodel.cli import app

    runner = CliRunner()
    common = ["eval", "sac", "--task", "reach-v3", "--reward", "dense", "--steps", "200", "--out", str(tmp_path),
              "--quiet", "--device", "cpu"]
    res = runner.invoke(app, common + ["--num-envs", "3"])
    assert res.exit_code == 2 and "multiple of --num-envs 3" in res.output
    res = runner.invoke(app, common + ["--update-mode", "graph"])
    assert res.exit_code == 2 and "CUDA" in res.output
    res = runner.invoke(app, common + ["--update-mode", "fast"])
    assert res.exit_code == 2 and "--update-mode" in res.output
