"""Offline metrics, the model-based 1-of-6 table and reward curves: known-answer stub critics and a real tiny critic.

The stubs are oracles whose right answer is known (they see success in the pixels), so the tables must
show exactly 100% for them and exactly 0% when their scores are reversed. The motion baseline is checked
against a hand computation on the same frames; the real tiny critic (trained here through the CLI) is
checked against scores computed by hand from the critic itself.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import ListedUnits
from typer.testing import CliRunner

from vlcmodel.cli import app
from vlcmodel.model.preprocess import CLIP_MEAN, CLIP_STD

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Toy shards (real WebDataset sink) and a tiny critic trained on them for a few steps."""
    from vlcdata.sources.toy import write_toy_dataset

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


# -- known-answer stub critics (test oracles, never product code) ---------------------------------------------
def to_uint8(pixels: torch.Tensor) -> np.ndarray:
    """CLIP-normalised [..., 3, S, S] -> the uint8 [..., S, S, 3] frames they came from."""
    mean, std = torch.tensor(CLIP_MEAN).view(3, 1, 1), torch.tensor(CLIP_STD).view(3, 1, 1)
    return (pixels.cpu().float() * std + mean).mul(255).round().clamp(0, 255).to(torch.uint8).movedim(-3, -1).numpy()


class StubCritic:
    """The interface the evaluators use: encode_frames / encode_text / score_features / score_matrix."""

    def __init__(self, image_size: int, sign: float = 1.0) -> None:
        self.config = SimpleNamespace(max_frames=12)
        self.image_size, self.sign, self.device = image_size, sign, torch.device("cpu")

    def score_matrix(self, text, frames, mask=None):
        c, (v, t, _) = text.shape[0], frames.shape
        rows = self.score_features(text.repeat_interleave(v, 0), frames.repeat(c, 1, 1),
                                   None if mask is None else mask.repeat(c, 1))
        return rows.view(c, v, t)


class ToyOracle(StubCritic):
    """Toy push videos: score at t = how far the red block is from the centre towards the caption's side.

    A success ends on its target (reach = 12 px at 32 px), a failure stalls at most halfway or drifts to
    another side, so the oracle ranks every success above every failure, and its own caption first.
    """

    def encode_text(self, captions: list[str]) -> torch.Tensor:
        from vlcdata.sources.toy import TASKS

        directions = {cap: d for cap, d in TASKS.values()}
        return torch.tensor([directions[c] for c in captions], dtype=torch.float32)

    def block_position(self, frames: np.ndarray) -> np.ndarray:
        """uint8 [T, S, S, 3] -> [T, 2] red block centre relative to the image centre (pixels)."""
        red = (frames[..., 0] > 170) & (frames[..., 1] < 110) & (frames[..., 2] < 110)
        ys, xs = np.mgrid[: frames.shape[1], : frames.shape[2]]
        centre = (self.image_size - 1) / 2
        return np.stack([[ys[r].mean() - centre, xs[r].mean() - centre] for r in red]).astype(np.float32)

    def encode_frames(self, pixels: torch.Tensor) -> torch.Tensor:
        frames = to_uint8(pixels)
        return torch.from_numpy(np.stack([self.block_position(v) for v in frames]))

    def score_features(self, text, frames, mask=None):
        return self.sign * (frames * text[:, None, :]).sum(-1)


class KnownSuccessOracle(StubCritic):
    """Meta-World videos: scores a video by how close it is to one of the given successful videos.

    It also records every batch of videos it is shown, so the test can recompute the motion rule on them.
    """

    def __init__(self, successes: list[np.ndarray], image_size: int, sign: float = 1.0) -> None:
        super().__init__(image_size, sign)
        self.successes = torch.from_numpy(np.stack(successes)).float()  # [K, n, S, S, 3]
        self.seen: list[np.ndarray] = []

    def encode_text(self, captions: list[str]) -> torch.Tensor:
        return torch.zeros(len(captions), 1)

    def encode_frames(self, pixels: torch.Tensor) -> torch.Tensor:
        frames = to_uint8(pixels)
        self.seen.append(frames)
        return torch.from_numpy(frames).float()  # [B, n, S, S, 3] as "features"

    def score_features(self, text, frames, mask=None):
        dist = (frames[:, None] - self.successes[None]).abs().flatten(3).mean(-1)  # [B, K, n]
        return -self.sign * dist.min(1).values


def pairwise_auroc(pos: list[float], neg: list[float]) -> float:
    return float(np.mean([1.0 if p > q else 0.5 if p == q else 0.0 for p in pos for q in neg]))


def stored_episodes(spec: str):
    from vlcmodel.reward.score import iter_shard_episodes

    return list(iter_shard_episodes(spec))


def hand_motion(ep) -> float:
    """The motion rule by hand: toy episodes store 16 distinct frames, and the 12 sampled include both ends."""
    frames = ep.frames().astype(float)
    return float(np.abs(frames[-1] - frames[0]).mean())


# -- offline ------------------------------------------------------------------------------------------------
def test_offline_table_and_json(trained, monkeypatch):
    """The oracle scores 100% through the CLI, its reverse 0%; the motion row matches a hand computation."""
    import vlcmodel.eval.cli as eval_cli

    root, _ = trained
    spec = str(root / "test" / "test-*.tar")
    episodes = stored_episodes(spec)
    motion = [hand_motion(ep) for ep in episodes]
    success = [bool(ep.meta["success"]) for ep in episodes]
    tasks = sorted({ep.meta["task"] for ep in episodes})
    motion_auroc = pairwise_auroc([m for m, s in zip(motion, success, strict=True) if s],
                                  [m for m, s in zip(motion, success, strict=True) if not s])
    motion_task = {t: pairwise_auroc([m for m, s, ep in zip(motion, success, episodes, strict=True)
                                      if s and ep.meta["task"] == t],
                                     [m for m, s, ep in zip(motion, success, episodes, strict=True)
                                      if not s and ep.meta["task"] == t]) for t in tasks}
    for sign, expected in ((1.0, 1.0), (-1.0, 0.0)):
        monkeypatch.setattr(eval_cli, "_load_critic", lambda path, device, sign=sign: ToyOracle(32, sign))
        out = root / f"offline{sign:+.0f}.json"
        res = runner.invoke(app, ["eval", "offline", "--critic", "stub", "--shards", spec, "--out", str(out),
                                  "--quiet"])
        assert res.exit_code == 0, res.output
        result = json.loads(out.read_text())
        assert (result["episodes"], result["successes"], result["captions"]) == (16, 8, 4)
        assert result["left_out_no_caption"] == {"failures": 0, "successes": 0}
        assert result["auroc"] == expected and result["retrieval_r1"] == expected
        assert {t: e["auroc"] for t, e in result["per_task"].items()} == dict.fromkeys(tasks, expected)
        assert result["group_accuracy"] is None and result["groups"] == 0  # toy episodes carry no groups
        base = result["baselines"]
        assert base["motion"]["auroc"] == pytest.approx(motion_auroc)
        assert {t: e["auroc"] for t, e in base["motion"]["per_task"].items()} == pytest.approx(motion_task)
        assert base["motion"]["group_accuracy"] is None
        assert base["chance"] == {"auroc": 0.5, "group_accuracy": None, "retrieval_r1": 0.25}
        assert "| | episodes | VLC | motion (last vs first frame) | chance |" in res.output
        assert (f"| AUROC, success vs failure | 16 | {100 * expected:.1f} | {100 * motion_auroc:.1f} | 50.0 |"
                in res.output)
        assert f"| R@1, video to caption (4 captions) | 8 | {100 * expected:.1f} | - | 25.0 |" in res.output
        assert "0 failures had no caption" in res.output
    # monotonicity of the oracle: Spearman of its per-frame scores on the 12 sampled frames, by hand
    from scipy.stats import spearmanr

    from vlcdata.core.sampling import eval_indices

    oracle, rhos = ToyOracle(32), []
    for ep in episodes:
        if ep.meta["success"]:
            idx, _ = eval_indices(ep.num_frames, 12)
            pos = oracle.block_position(ep.frames(idx))
            rhos.append(spearmanr(np.arange(12), pos @ oracle.encode_text([ep.meta["caption"]])[0].numpy()).statistic)
    assert json.loads((root / "offline+1.json").read_text())["monotonicity_spearman"] == pytest.approx(np.mean(rhos))


def test_offline_group_accuracy_with_oracle_and_motion(trained):
    """1-of-3 groups: the oracle is right on all, its reverse on none; chance 1/3; motion by hand."""
    from vlcmodel.eval.offline import encode_episodes, offline_metrics

    root, _ = trained
    episodes = stored_episodes(str(root / "test" / "test-*.tar"))
    # per task: its first success with both of its failures form a group; its other success stays ungrouped
    first: dict[str, str] = {}
    groups = []
    for ep in episodes:
        t = ep.meta["task"]
        if ep.meta["success"] and t in first:
            groups.append(None)
        else:
            first.setdefault(t, ep.key)
            groups.append(f"g-{t}")
    motion_right = []
    for g in sorted({g for g in groups if g}):
        members = [(hand_motion(ep), ep.meta["success"]) for ep, gg in zip(episodes, groups, strict=True) if gg == g]
        assert len(members) == 3 and sum(s for _, s in members) == 1
        motion_right.append(max(m for m, s in members if s) > max(m for m, s in members if not s))
    for sign, expected in ((1.0, 1.0), (-1.0, 0.0)):
        oracle = ToyOracle(32, sign)
        videos = encode_episodes(oracle, iter(episodes))
        assert [v["motion"] for v in videos] == pytest.approx([hand_motion(ep) for ep in episodes])
        for v, g in zip(videos, groups, strict=True):
            v["group"] = g
        result = offline_metrics(oracle, videos)
        assert result["groups"] == 4 and result["group_episodes"] == 12
        assert result["group_accuracy"] == expected
        assert result["baselines"]["chance"]["group_accuracy"] == pytest.approx(1 / 3)
        assert result["baselines"]["motion"]["group_accuracy"] == np.mean(motion_right)


def test_offline_real_critic_matches_hand_computation(trained):
    """The trained tiny critic through the CLI: AUROC and group accuracy equal scores computed by hand."""
    from vlcmodel.eval.offline import encode_episodes, offline_metrics
    from vlcmodel.model.checkpoint import load_critic

    root, critic_dir = trained
    spec = str(root / "test" / "test-*.tar")
    out = root / "offline-real.json"
    res = runner.invoke(app, ["eval", "offline", "--critic", str(critic_dir), "--shards", spec, "--out", str(out),
                              "--quiet"])
    assert res.exit_code == 0, res.output
    result = json.loads(out.read_text())
    critic = load_critic(critic_dir).eval()
    episodes = stored_episodes(spec)
    captions = {ep.meta["task"]: ep.meta["caption"] for ep in episodes if ep.meta["caption"]}
    videos = encode_episodes(critic, iter(episodes))
    with torch.inference_mode():
        finals = [float(critic.score_features(critic.encode_text([captions[v["task"]]]), v["features"][None],
                                              v["mask"][None])[0, int(v["mask"].sum()) - 1]) for v in videos]
    pos = [f for f, v in zip(finals, videos, strict=True) if v["success"]]
    neg = [f for f, v in zip(finals, videos, strict=True) if not v["success"]]
    assert result["auroc"] == pytest.approx(pairwise_auroc(pos, neg), abs=1e-6)
    motion = [hand_motion(ep) for ep in episodes]
    assert result["baselines"]["motion"]["auroc"] == pytest.approx(pairwise_auroc(
        [m for m, ep in zip(motion, episodes, strict=True) if ep.meta["success"]],
        [m for m, ep in zip(motion, episodes, strict=True) if not ep.meta["success"]]))
    # groups of 2 (each task once as success, once as failure per 8 episodes)
    for i, v in enumerate(videos):
        v["group"] = f"{v['task']}-{i // 8}"
    grouped = offline_metrics(critic, videos)
    expected = []
    for g in {v["group"] for v in videos}:
        members = [(f, v["success"]) for f, v in zip(finals, videos, strict=True) if v["group"] == g]
        if any(s for _, s in members) and not all(s for _, s in members):
            expected.append(max(f for f, s in members if s) > max(f for f, s in members if not s))
    assert grouped["groups"] == len(expected) == 8
    assert grouped["group_accuracy"] == pytest.approx(np.mean(expected))


# -- captions of failures -------------------------------------------------------------------------------------
class _CaptionCases(ListedUnits):
    """Episodes of a (non-)Meta-World source whose task names exist in the Meta-World catalog."""

    def __init__(self, units: list, source: str) -> None:
        super().__init__(units)
        self.source = source

    def read_unit(self, unit, writer) -> None:
        from vlcdata.sources.toy import toy_episode

        spec = [("s1", True, "reach-v3", "g1", "Grasp the red block"), ("f1", False, "reach-v3", "g1", None),
                ("s2", True, "reach-v3", "g2", "Grasp the blue block"), ("f2", False, "reach-v3", "g2", None),
                ("f3", False, "reach-v3", "g3", None), ("f4", False, "push-v3", "g4", None)]
        for i, (name, ok, task, group, caption) in enumerate(spec):
            ep = toy_episode(i, "push-left", ok, "test", size=32)
            writer.add(dataclasses.replace(ep, key=f"{self.source}_{name}", source=self.source, task=task,
                                           group=group, caption=caption))


def _vlmbench_like_shards(out: Path, source: str) -> str:
    from vlcdata.pipeline.job import DatasetJob, write_dataset
    from vlcdata.pipeline.units import WorkUnit

    units = [WorkUnit(0, "all")]
    write_dataset(DatasetJob(out_dir=out, source=_CaptionCases(units, source), units=units,
                             fingerprint={"s": source}, command="test", workers=0, quiet=True))
    return str(out / "*.tar")


def test_failure_captions_come_from_the_shards(tmp_path):
    from vlcmodel.reward.captions import ScoringCaptions

    metas = {ep.meta["key"]: ep.meta for ep in stored_episodes(_vlmbench_like_shards(tmp_path / "v", "vlmbench"))}
    captions = ScoringCaptions(metas.values())
    chosen = {k.split("_")[1]: captions.lookup(m) for k, m in metas.items()}
    assert chosen == {"s1": "Grasp the red block", "f1": "Grasp the red block",  # its group's success
                      "s2": "Grasp the blue block", "f2": "Grasp the blue block",  # not the task's first caption
                      "f3": "Grasp the red block",  # no success in its group: its task's
                      "f4": None}  # no success of its task and not Meta-World: never the catalog's caption
    assert not captions.settled(metas["vlmbench_f3"]) and captions.settled(metas["vlmbench_f2"])
    from vlcdata.sim.metaworld import caption

    mw = ScoringCaptions([{**m, "source": "metaworld"} for m in metas.values()])
    assert mw.lookup({**metas["vlmbench_f4"], "source": "metaworld"}) == caption("push-v3")


def test_score_uses_the_same_caption_rule(trained, tmp_path):
    """`vlcmodel score`'s episodes get the captions `eval offline` uses; a failure with none is an error."""
    from vlcdata.core.errors import UserError
    from vlcmodel.model.checkpoint import load_critic
    from vlcmodel.reward.score import iter_shard_episodes, score_stored

    critic = load_critic(trained[1]).eval()
    spec = _vlmbench_like_shards(tmp_path / "v", "vlmbench")
    results = score_stored(critic, iter_shard_episodes(spec), limit=5)
    assert [r["caption"] for r in results] == ["Grasp the red block", "Grasp the red block", "Grasp the blue block",
                                               "Grasp the blue block", "Grasp the red block"]
    with pytest.raises(UserError, match="vlmbench_f4: no caption known"):
        score_stored(critic, iter_shard_episodes(spec), limit=6)


def test_offline_on_other_sources_never_imports_mujoco(trained, tmp_path):
    """VLMbench-like shards: the failure without a caption is left out and counted; MuJoCo is never imported."""
    _, critic = trained
    spec = _vlmbench_like_shards(tmp_path / "v", "vlmbench")
    out = tmp_path / "offline.json"
    code = ("import sys; from typer.testing import CliRunner; from vlcmodel.cli import app; "
            f"r = CliRunner().invoke(app, ['eval', 'offline', '--critic', {str(critic)!r}, '--shards', {spec!r}, "
            f"'--out', {str(out)!r}, '--quiet']); print(r.output); assert r.exit_code == 0, r.output; "
            "assert 'mujoco' not in sys.modules and 'metaworld' not in sys.modules, 'imported MuJoCo'")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 failures had no caption in these shards" in proc.stdout
    result = json.loads(out.read_text())
    assert result["left_out_no_caption"] == {"failures": 1, "successes": 0}
    assert (result["episodes"], result["successes"], result["captions"]) == (5, 2, 2)


# -- rank -----------------------------------------------------------------------------------------------------
def expert_videos(task: str, inits: int, size: int) -> list[np.ndarray]:
    """The successful expert runs `eval rank` compares against (12 sampled frames each), rendered here."""
    from vlcdata.core.sampling import eval_indices
    from vlcdata.sim import metaworld as mw
    from vlcmodel.eval.rank import rollout, scene_seed

    env, policy = mw.make_env(task, 0), mw.expert_policy(task)
    videos = []
    with mw.FrameRenderer(env, camera="corner", size=size) as renderer:
        for init in range(inits):
            states, ok, length = rollout(env, policy, task, scene_seed(0, task, init), None, 200)
            assert ok
            idx, _ = eval_indices(length, 12)
            videos.append(np.stack([renderer.render_state(states[i]) for i in idx]))
    return videos


def test_rank_table(trained, tmp_path, monkeypatch):
    """The oracle is right on every init through the CLI, its reverse on none; motion rule and chance by hand."""
    import vlcmodel.eval.cli as eval_cli
    from vlcmodel.eval.rank import Column, evaluate_column

    oracle = KnownSuccessOracle(expert_videos("reach-v3", 2, 32), 32)
    monkeypatch.setattr(eval_cli, "_load_critic", lambda path, device: oracle)
    out = tmp_path / "rank.json"
    res = runner.invoke(app, ["eval", "rank", "--critic", "stub", "--tasks", "reach-v3", "--inits", "2",
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    row = data["rows"][0]
    assert (row["task"], row["inits"], row["skipped"], row["accuracy"], data["mean"]) == ("reach-v3", 2, 0, 1.0, 1.0)
    # the motion rule on the very videos the critic saw (one batch of 1 + 5 per init, success first)
    assert len(oracle.seen) == 2 and all(v.shape == (6, 12, 32, 32, 3) for v in oracle.seen)
    motion = [np.abs(batch[:, -1].astype(float) - batch[:, 0]).mean((1, 2, 3)) for batch in oracle.seen]
    right = [float(m[0] > m[1:].max()) for m in motion]
    margin = [float(m[0] - m[1:].max()) for m in motion]
    mrow = data["baselines"]["motion"]["rows"][0]
    assert (mrow["label"], mrow["inits"], mrow["accuracy"]) == ("reach", 2, np.mean(right))
    assert mrow["mean_margin"] == pytest.approx(np.mean(margin))
    assert data["baselines"]["motion"]["mean"] == mrow["accuracy"]
    assert data["baselines"]["chance"] == pytest.approx(1 / 6)
    paper = {p["name"]: p for p in data["paper"]["rows"]}
    assert paper["VLC"]["accuracy"] == {"reach": 0.82} and paper["RoboCLIP"]["mean"] == 0.14
    assert not paper["LOReL"]["mean_is_reported"]
    table = out.with_suffix(".md").read_text()
    assert table.startswith("| | reach | Mean |\n| --- | ---: | ---: |\n| VLC | 100 | **100** |\n")
    assert f"| motion (last vs first frame) | {100 * np.mean(right):.0f} | {100 * np.mean(right):.0f} |" in table
    assert "| chance (1 of 6) | 17 | 17 |" in table and "| RoboCLIP (paper) | 14 | 14 |" in table
    assert "not measured here" in table and table in res.output + "\n"
    # reversed oracle, same videos: wrong on every init
    reverse = KnownSuccessOracle(expert_videos("reach-v3", 1, 32), 32, sign=-1.0)
    crow, _ = evaluate_column(reverse, Column("reach-v3", "both"), inits=1, resolution=32)
    assert (crow["inits"], crow["accuracy"]) == (1, 0.0)


def test_rank_real_critic(trained, tmp_path):
    """The trained tiny critic through the CLI; its motion row is the oracle's (same frames, same rule)."""
    from vlcmodel.eval.rank import Column, evaluate_column

    _, critic = trained
    out = tmp_path / "rank.json"
    res = runner.invoke(app, ["eval", "rank", "--critic", str(critic), "--tasks", "reach-v3", "--inits", "1",
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    row = data["rows"][0]
    assert row["inits"] == 1 and row["accuracy"] == float(row["mean_margin"] > 0)
    oracle = KnownSuccessOracle(expert_videos("reach-v3", 1, 32), 32)
    _, mrow = evaluate_column(oracle, Column("reach-v3", "both"), inits=1, resolution=32)
    assert data["baselines"]["motion"]["rows"][0] == mrow
    m = np.abs(oracle.seen[0][:, -1].astype(float) - oracle.seen[0][:, 0]).mean((1, 2, 3))
    assert mrow["mean_margin"] == pytest.approx(m[0] - m[1:].max())


def test_paper_rows_full_mw10_use_reported_means():
    from vlcdata.sim import metaworld as mw
    from vlcmodel.eval.baselines import paper_rows
    from vlcmodel.eval.rank import columns_for

    cols = columns_for(mw.resolve_tasks(None, "mw10"))
    paper = {p["name"]: p for p in paper_rows([(c.task, c.mode, c.label) for c in cols])["rows"]}
    assert len(cols) == 12 and all(None not in p["accuracy"].values() for p in paper.values())
    assert {n: p["mean"] for n, p in paper.items()} == {"VLC": 0.80, "RoboCLIP": 0.46, "LOReL": 0.36}
    assert paper["LOReL"]["accuracy"]["assembly (grasp)"] == 1.0
    assert paper_rows([("drawer-open-v3", "both", "drawer-open")]) is None


def test_wrong_target_runs_fail_and_expert_succeeds():
    from vlcdata.sim import metaworld as mw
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
