"""SAC on real Meta-World: the batched networks are the paper's networks; smoke runs of every reward; resume."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vlcmodel.eval.sac.agent import Actor, QEnsemble, SACAgent, SACConfig
from vlcmodel.eval.sac.run import RunConfig, read_metrics, train_run


@pytest.mark.numerics
def test_q_ensemble_equals_two_separate_mlps():
    torch.manual_seed(0)
    q = QEnsemble(39, 4, 400, 3)
    obs, act = torch.randn(8, 39), torch.randn(8, 4)
    out = q(obs, act)
    assert out.shape == (2, 8)
    for m in range(2):
        x = torch.cat([obs, act], 1)
        for i, (w, b) in enumerate(zip(q.weights, q.biases, strict=True)):
            x = x @ w[m] + b[m, 0]
            x = torch.relu(x) if i < 3 else x
        torch.testing.assert_close(out[m], x[:, 0], rtol=1e-4, atol=1e-5)
    assert [tuple(w.shape[1:]) for w in q.weights] == [(43, 400), (400, 400), (400, 400), (400, 1)]


@pytest.mark.numerics
def test_actor_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = Actor(39, 4, 400, 3, -np.ones(4), np.ones(4))
    obs = torch.randn(16, 39)
    torch.manual_seed(1)
    action, logp, _ = actor.sample(obs)
    mean, log_std = actor(obs)
    torch.manual_seed(1)
    x = mean + log_std.exp() * torch.randn_like(mean)
    normal = torch.distributions.Normal(mean, log_std.exp())
    expected = (normal.log_prob(x) - torch.log(1 - torch.tanh(x).pow(2) + 1e-6)).sum(1)
    torch.testing.assert_close(logp, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(action, torch.tanh(x))
    # the deterministic action is sample's mean output, and drawing it leaves the global RNG untouched
    state = torch.get_rng_state()
    torch.testing.assert_close(actor.mode(obs), actor.sample(obs)[2], rtol=0, atol=0)
    torch.set_rng_state(state)
    actor.mode(obs)
    assert torch.equal(torch.get_rng_state(), state)


def test_update_reduces_td_error_and_checkpoint_roundtrip(tmp_path, one_thread):
    cfg = SACConfig(hidden=64, batch_size=64)
    agent = SACAgent(5, 2, -np.ones(2), np.ones(2), cfg)
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(64, 5, generator=g), torch.rand(64, 2, generator=g) * 2 - 1
    rew, nxt, done = obs[:, 0], torch.randn(64, 5, generator=g), torch.ones(64)  # terminal: Q target = r
    before = (agent.qf(obs, act) - rew).pow(2).mean().item()
    for step in range(200):
        agent.update(obs, act, rew, nxt, done, global_step=step)
    assert (agent.qf(obs, act) - rew).pow(2).mean().item() < before
    clone = SACAgent(5, 2, -np.ones(2), np.ones(2), cfg)
    clone.load_state_tensors(agent.state_tensors())
    for a, b in zip(agent.state_tensors().values(), clone.state_tensors().values(), strict=True):
        torch.testing.assert_close(a, b)


def _cfg(reward: str, **kw) -> RunConfig:
    base = dict(task="reach-v3", reward=reward, seed=0, steps=300, episode_steps=100, eval_every=150,
                eval_episodes=2, checkpoint_every=100, resolution=32,
                sac=SACConfig(batch_size=32, learning_starts=100))
    base.update(kw)
    return RunConfig(**base)


@pytest.mark.parametrize("reward", ["sparse", "dense"])
def test_sac_smoke_state_rewards(tmp_path, reward, one_thread):
    evals = train_run(_cfg(reward), tmp_path, torch.device("cpu"))
    assert [e["step"] for e in evals] == [150, 300]
    run = tmp_path / reward / "seed0"
    assert (run / "done.json").exists() and (run / "checkpoint" / "agent.safetensors").exists()
    assert np.load(run / "checkpoint" / "buffer.npy").shape == (300, 2 * 39 + 4 + 2)
    # updates start after step 100; a row every 100 steps from the latest update's tensors
    rows = read_metrics(run / "metrics.jsonl")
    assert [r["step"] for r in rows] == [200, 300]
    assert set(rows[-1]) == {"step", "q_loss", "q_values", "actor_loss", "alpha", "alpha_loss", "episodes",
                             "steps_per_s"}
    assert rows[-1]["episodes"] == 2 and len(rows[-1]["q_values"]) == 2 and rows[-1]["q_loss"] > 0
    # the last row is the agent that the step-300 checkpoint saved
    from safetensors.torch import load_file

    log_alpha = load_file(str(run / "checkpoint" / "agent.safetensors"))["log_alpha"]
    assert rows[-1]["alpha"] == float(log_alpha.exp())  # the same float32 exp, rounded to a Python float once
    # the curve holds what the evaluator measured of the saved agent at the end
    curve = json.loads((run / "curve.json").read_text())
    assert [e["success_rate"] for e in curve["evaluations"]] == [e["success_rate"] for e in evals]


class _Scripted:
    """A known policy behind the agent's `act`: Meta-World's scripted expert, or no motion at all."""

    def __init__(self, task: str, expert: bool) -> None:
        from vlcdata.sim.metaworld import expert_policy

        self.policy = expert_policy(task) if expert else None

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        assert deterministic  # evaluation uses the policy's mean
        if self.policy is None:
            return np.zeros((len(obs), 4), dtype=np.float32)
        return np.stack([np.clip(self.policy.get_action(o), -1, 1) for o in obs]).astype(np.float32)


@pytest.mark.parametrize("expert,rate", [(True, 1.0), (False, 0.0)])
def test_evaluator_gives_the_success_rate_of_a_known_policy(expert, rate):
    """The scripted expert reaches every goal in 150 steps; a robot that never moves reaches none of them."""
    from vlcmodel.eval.sac.run import Evaluator

    cfg = _cfg("sparse", episode_steps=150, eval_episodes=4)
    assert Evaluator(cfg, parallel=2)(_Scripted("reach-v3", expert)) == rate


@pytest.mark.numerics
def test_sac_smoke_vlc_reward_and_resume(tmp_path, one_thread):
    from vlcmodel.model.checkpoint import build_critic, save_critic

    critic = build_critic("tiny", image_size=32)
    torch.nn.init.normal_(critic.head.weight, std=1.0)  # a new critic's score head is zero: make rewards vary
    save_critic(critic, tmp_path / "critic")
    cfg = _cfg("vlc", steps=200, critic=str(tmp_path / "critic"))
    evals = train_run(cfg, tmp_path / "out", torch.device("cpu"))
    assert [e["step"] for e in evals] == [150, 200]
    buf = np.load(tmp_path / "out" / "vlc" / "seed0" / "checkpoint" / "buffer.npy")
    rewards = buf[:, 39 + 4]
    assert rewards[0] == 0.0 and np.abs(rewards).sum() > 0  # r_1 = 0, then the critic's (normalised) reward
    digest200 = _run_digest(tmp_path / "out" / "vlc" / "seed0")
    # the checkpoint as the single-env loop of before wrote it: the normaliser's state as floats
    state_file = tmp_path / "out" / "vlc" / "seed0" / "checkpoint" / "state.json"
    state = json.loads(state_file.read_text())
    assert "num_envs" not in state["config"] and "updates_per_step" not in state["config"]["sac"]
    assert state["normalizer"]["count"] == [200.0001]
    state["normalizer"] = {k: v[0] for k, v in state["normalizer"].items()}
    state_file.write_text(json.dumps(state))
    # a run killed after its step-200 checkpoint logged a row past it and a torn line: resume drops both
    metrics = tmp_path / "out" / "vlc" / "seed0" / "metrics.jsonl"
    assert [r["step"] for r in read_metrics(metrics)] == [200]
    with open(metrics, "a") as fh:
        fh.write(json.dumps({"step": 250}) + "\n" + '{"step": 26')
    # extending the run resumes from that checkpoint (the buffer keeps the first 200 transitions)
    more = train_run(_cfg("vlc", steps=300, critic=str(tmp_path / "critic")), tmp_path / "out", torch.device("cpu"))
    assert [e["step"] for e in more] == [150, 200, 300]  # the old run's final evaluation is kept
    buf2 = np.load(tmp_path / "out" / "vlc" / "seed0" / "checkpoint" / "buffer.npy")
    np.testing.assert_array_equal(buf2[:200], buf)
    state = json.loads((tmp_path / "out" / "vlc" / "seed0" / "checkpoint" / "state.json").read_text())
    assert state["step"] == 300 and state["normalizer"]["count"] == [300.0001]
    assert [r["step"] for r in read_metrics(metrics)] == [200, 300]
    # resume is exact: the same run without the interruption, in this process on this machine, has the same
    # buffer, weights, optimiser state and reward normaliser, bit for bit
    straight = train_run(_cfg("vlc", steps=300, critic=str(tmp_path / "critic")), tmp_path / "straight",
                         torch.device("cpu"))
    assert straight == [e for e in more if e["step"] != 200]  # the cut run also evaluated where it stopped
    assert _run_digest(tmp_path / "straight" / "vlc" / "seed0") == _run_digest(tmp_path / "out" / "vlc" / "seed0")
    straight_state = json.loads((tmp_path / "straight" / "vlc" / "seed0" / "checkpoint" / "state.json").read_text())
    assert straight_state["normalizer"] == state["normalizer"]
    first200 = np.load(tmp_path / "straight" / "vlc" / "seed0" / "checkpoint" / "buffer.npy")[:200]
    assert hashlib.sha256(first200.tobytes()).hexdigest() == digest200[0]


def test_sac_options_come_from_the_config_dataclasses():
    """Each setting is declared once: every field of SACConfig/RunConfig (but seed and sac) is an option of
    `eval sac` with the dataclass's default (resolution: the critic's size unless given)."""
    import dataclasses

    import typer

    from vlcmodel.eval.cli import eval_app

    params = {p.name: p for p in typer.main.get_command(eval_app).commands["sac"].params}
    for cls in (SACConfig, RunConfig):
        for f in dataclasses.fields(cls):
            if f.name in ("seed", "sac"):
                assert f.name not in params
                continue
            default = None if f.name == "resolution" else (None if f.default is dataclasses.MISSING else f.default)
            assert params[f.name].default == default, f.name
    assert params["autotune"].secondary_opts == ["--no-autotune"]


def test_cli_sac_writes_summary_and_rejects_mistakes(tmp_path, one_thread):
    from vlcmodel.cli import app

    runner = CliRunner()
    common = ["eval", "sac", "--task", "reach-v3", "--steps", "200", "--episode-steps", "100", "--eval-every", "100",
              "--eval-episodes", "1", "--learning-starts", "100", "--batch-size", "16", "--out", str(tmp_path),
              "--quiet"]
    res = runner.invoke(app, common + ["--reward", "dense", "--seeds", "0,1"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["curves"]["dense"]["steps"] == [100, 200] and summary["curves"]["dense"]["seeds"] == [0, 1]
    assert (tmp_path / "curves.png").stat().st_size > 1000
    bad = runner.invoke(app, common + ["--reward", "shaped"])
    assert bad.exit_code == 2 and "--reward" in bad.output
    bad = runner.invoke(app, common + ["--reward", "vlc"])
    assert bad.exit_code == 2 and "--critic" in bad.output


def _tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        h.update(k.encode())
        h.update(tensors[k].contiguous().numpy().tobytes())
    return h.hexdigest()


def _run_digest(run) -> tuple[str, str]:
    """(sha256 of the checkpoint's buffer bytes, sha256 of its agent tensors)."""
    from safetensors.torch import load_file

    buf = np.load(run / "checkpoint" / "buffer.npy")
    return hashlib.sha256(buf.tobytes()).hexdigest(), _tensors_sha256(load_file(str(run / "checkpoint" /
                                                                                   "agent.safetensors")))
