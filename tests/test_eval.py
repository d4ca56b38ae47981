"""Offline metrics, the model-based 1-of-6 table and reward curves, on a tiny critic trained here."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vlcmodel.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Toy shards (real WebDataset sink) and a tiny critic trained on them for a few steps."""
    from vlcmodel.toy import write_toy_dataset

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("eval")
    write_toy_dataset(root / "train", split="train", episodes=32, shards=2, size=32)
    write_toy_dataset(root / "test", split="test", episodes=16, shards=1, size=32, seed=1)
    res = runner.invoke(app, ["train", "--shards", str(root / "train" / "train-*.tar"), "--out", str(root / "run"),
                              "--clip", "tiny", "--image-size", "32", "--steps", "10", "--batch-size", "8",
                              "--workers", "0", "--quiet"])
    assert res.exit_code == 0, res.output
    yield root, root / "run" / "best"
    torch.set_num_threads(before)


def test_offline_table_and_json(trained):
    root, critic = trained
    out = root / "offline.json"
    res = runner.invoke(app, ["eval", "offline", "--critic", str(critic), "--shards", str(root / "test" / "test-*.tar"),
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "| task | episodes | AUROC | R@1 |" in res.output and "monotonicity" in res.output
    result = json.loads(out.read_text())
    assert result["episodes"] == 16 and result["successes"] == 8 and result["captions"] == 4
    assert 0.0 <= result["auroc"] <= 1.0 and 0.0 <= result["retrieval_r1"] <= 1.0
    assert -1.0 <= result["monotonicity_spearman"] <= 1.0
    assert set(result["per_task"]) == {"push-left", "push-right", "push-up", "push-down"}
    assert result["group_accuracy"] is None  # toy episodes carry no groups


def test_group_accuracy_matches_hand_computation(trained):
    from vlcmodel.checkpoint import load_critic
    from vlcmodel.eval.offline import encode_episodes, offline_metrics
    from vlcmodel.score import iter_shard_episodes

    root, critic_dir = trained
    critic = load_critic(critic_dir).eval()
    videos = encode_episodes(critic, iter_shard_episodes(str(root / "test" / "test-*.tar")))
    groups: dict[str, list[int]] = {}
    for i, v in enumerate(videos):  # toy: per 8 episodes each task once as success, once as failure
        v["group"] = f"{v['task']}-{i // 8}"
        groups.setdefault(v["group"], []).append(i)
    result = offline_metrics(critic, videos)
    captions = {v["task"]: v["caption"] for v in videos if v["caption"]}
    with torch.inference_mode():
        finals = []
        for v in videos:
            s = critic.score_features(critic.encode_text([captions[v["task"]]]), v["features"][None], v["mask"][None])
            finals.append(float(s[0, int(v["mask"].sum()) - 1]))
    expected = []
    for members in groups.values():
        flags = [videos[i]["success"] for i in members]
        if any(flags) and not all(flags):
            expected.append(videos[max(members, key=lambda i: finals[i])]["success"])
    assert result["groups"] == len(expected) > 0
    assert result["group_accuracy"] == pytest.approx(np.mean(expected))


def test_rank_table(trained, tmp_path):
    _, critic = trained
    out = tmp_path / "rank.json"
    res = runner.invoke(app, ["eval", "rank", "--critic", str(critic), "--tasks", "reach-v3", "--inits", "2",
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "| | reach | Mean |" in res.output and "| VLC |" in res.output
    data = json.loads(out.read_text())
    row = data["rows"][0]
    assert row["task"] == "reach-v3" and row["inits"] + row["skipped"] == 2 and row["inits"] >= 1
    assert row["accuracy"] in (0.0, 0.5, 1.0) and data["mean"] == row["accuracy"]
    assert out.with_suffix(".md").read_text().startswith("| | reach | Mean |")


def test_wrong_target_runs_fail_and_expert_succeeds():
    from vlcdata.sources import metaworld as mw
    from vlcmodel.eval.rank import WrongTarget, rollout

    env, policy = mw.make_env("faucet-open-v3", 0), mw.expert_policy("faucet-open-v3")
    _, ok, length = rollout(env, policy, "faucet-open-v3", 3, None, 200)
    assert ok and length < 200
    _, bad, bad_len = rollout(env, WrongTarget(policy, "both", np.array([0.25, 0.45, 0.2])), "faucet-open-v3", 3,
                              length - 1, 200)
    assert not bad and bad_len == length


def test_curves_png(trained, tmp_path):
    _, critic = trained
    out = tmp_path / "curves.png"
    res = runner.invoke(app, ["eval", "curves", "--critic", str(critic), "--task", "reach-v3", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(out.with_suffix(".json").read_text())
    succ, fail = data["episodes"]
    assert succ["success"] and not fail["success"] and len(succ["rewards"]) == len(fail["rewards"])
    assert succ["rewards"][0] == 0.0 and max(abs(x) for x in succ["normalized"]) == pytest.approx(1.0)


def test_eval_errors_are_one_line(tmp_path):
    res = runner.invoke(app, ["eval", "curves", "--critic", str(tmp_path), "--task", "reach-v3", "--out", "x.png"])
    assert res.exit_code == 2 and "not a critic directory" in res.output
    res = runner.invoke(app, ["eval", "rank", "--critic", str(tmp_path), "--tasks", "nope-v3"])
    assert res.exit_code == 2
