"""The mw40-cpu-rl recipe: the reward mix's known answers, the three arms end to end on a tiny budget (table
and plot written), and a kill -9 of the recipe followed by a rerun gives the same curves as an unbroken run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vlcmodel.model.checkpoint import build_critic, save_critic
from vlcmodel.reward.online import BatchedVLCReward

REPO = Path(__file__).resolve().parents[1]
TINY = ["--set", "tasks=reach-wall-v3", "--set", "seeds=0", "--set", "steps=200", "--set", "learning_starts=50",
        "--set", "eval_every=100", "--set", "eval_episodes=2", "--set", "checkpoint_every=100",
        "--set", "episode_steps=50", "--set", "hidden=32", "--set", "layers=1", "--set", "batch_size=16"]


@pytest.fixture(scope="module")
def critic_dir(tmp_path_factory):
    torch.manual_seed(0)
    critic = build_critic("tiny", image_size=32)
    torch.nn.init.normal_(critic.head.weight, std=1.0)  # a new critic's score head is zero: make rewards vary
    out = tmp_path_factory.mktemp("critic") / "critic"
    save_critic(critic, out)
    return out


def test_reward_mix_known_answers(critic_dir):
    """A success step adds exactly 50; the first step's critic term is exactly 0 (offset by S(v_1:1)); the
    second step's is (S_2 - S_1) divided by the running std of the discounted return, by hand."""
    from vlcmodel.model.checkpoint import load_critic

    critic = load_critic(str(critic_dir), device="cpu").eval()
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(3, 1, 32, 32, 3), dtype=np.uint8)

    def episode(success: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The same one-env video, with every step a success or none: rewards and raw scores per step."""
        reward = BatchedVLCReward(critic, "Reach the goal", 1, gamma=0.99)
        reward.reset(frames[0])
        steps = [reward.step(f, np.array([success]), np.zeros(1, dtype=bool)) for f in frames[1:]]
        return [r for r, _, _ in steps], [s for _, s, _ in steps]

    (fail1, fail2), (s1, s2) = episode(0.0)
    (win1, win2), _ = episode(1.0)
    assert fail1[0] == 0.0 and win1[0] == 50.0
    assert win2[0] == fail2[0] + 50.0  # the same float sum: critic term + 50 x success, nothing else
    # gymnasium NormalizeReward by hand: returns 0 then (S2 - S1); mean/var from (0, 1) with count 1e-4
    shift = s2[0] - s1[0]
    count, mean, var = 1e-4, 0.0, 1.0
    for ret in (0.0, shift):
        total = count + 1.0
        delta = ret - mean
        mean, var, count = mean + delta / total, (var * count + delta * delta * count / total) / total, total
    assert abs(shift) > 1e-4  # the tiny critic's scores move: the check is not 0 == 0
    assert fail2[0] == pytest.approx(shift / np.sqrt(var + 1e-8), rel=1e-12)  # float64, same formula reordered


def _recipe(root: Path, critic: Path, extra: list[str] | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    argv = [sys.executable, "-m", "pipelines", "mw40-cpu-rl", "--set", f"root={root}", "--set", f"critic={critic}",
            *TINY, *(extra or [])]
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, text=True)


def _curves(root: Path) -> dict[str, list]:
    return {str(p.relative_to(root)): json.loads(p.read_text())["evaluations"]
            for p in sorted((root / "rl" / "sac").glob("*/*/seed*/curve.json"))}


def test_three_arms_end_to_end_and_kill9_resume(tmp_path, critic_dir):
    whole = _recipe(tmp_path / "a", critic_dir)
    out, _ = whole.communicate(timeout=600)
    assert whole.returncode == 0, out
    rl = tmp_path / "a" / "rl"
    md = (rl / "results.md").read_text()
    assert "| reach-wall-v3 |" in md and "sparse only" in md and "hidden units: 32 (paper: 400)" in md
    assert (rl / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    results = json.loads((rl / "results.json").read_text())
    row = results["rows"][0]
    for reward in ("sparse", "vlc", "dense"):
        mean, stderr, seeds = row["at_budget"][reward]  # every arm reached the budget
        assert seeds == 1 and 0.0 <= mean <= 1.0 and stderr == 0.0
    curves = _curves(tmp_path / "a")
    assert len(curves) == 3 and all([e["step"] for e in c] == [100, 200] for c in curves.values())

    # the same recipe killed (SIGKILL to its whole process group) once a run has checkpointed, then rerun
    broken = _recipe(tmp_path / "b", critic_dir, ["--set", "jobs=1"])
    deadline = time.time() + 300
    while not list((tmp_path / "b").glob("rl/sac/*/*/seed*/checkpoint/state.json")):
        assert broken.poll() is None and time.time() < deadline, "no checkpoint before the recipe ended"
        time.sleep(0.2)
    os.killpg(broken.pid, signal.SIGKILL)
    broken.wait()
    assert not (tmp_path / "b" / "rl" / "results.md").exists()
    resumed = _recipe(tmp_path / "b", critic_dir, ["--set", "jobs=1"])
    out, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, out
    assert _curves(tmp_path / "b") == curves  # same evaluations, step for step (same machine, same code)


def test_kill9_of_the_recipe_process_alone_stops_its_runs(tmp_path):
    """A kill -9 of the runner's pid (not of its process group, as `kill -9 PID` does) also ends the fan-out
    and the runs under it, so a rerun never runs beside an old run still writing the same files."""
    marker = tmp_path / "started"
    sleeper = [sys.executable, "-c", f"import pathlib, time; pathlib.Path({str(marker)!r}).touch(); time.sleep(120)"]
    script = ("import sys; from pathlib import Path; from pipelines.runner import Step, run; "
              f"run('t', Path({str(tmp_path)!r}), iter([Step('fan', [sys.executable, '-m', 'pipelines.parallel', "
              f"'--jobs', '1', '--commands', {json.dumps(json.dumps([sleeper]))}])]))")
    runner = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                              start_new_session=True)
    deadline = time.time() + 60
    while not marker.exists():
        assert runner.poll() is None and time.time() < deadline, "the run under the fan-out never started"
        time.sleep(0.1)
    os.kill(runner.pid, signal.SIGKILL)  # the runner alone: its children are not signalled by us
    runner.wait()
    deadline = time.time() + 20
    while _group_alive(runner.pid):
        assert time.time() < deadline, "a process of the killed recipe is still running"
        time.sleep(0.1)


def _group_alive(pgid: int) -> bool:
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and os.getpgid(int(proc.name)) == pgid:
                state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
                if state != "Z":
                    return True
        except (OSError, ProcessLookupError):
            continue
    return False


def test_short_history_repeat_scores_twelve_valid_frames(critic_dir):
    """`repeat`: a 3-frame history is 12 valid positions (frames repeated, first and last kept), scored at the
    last position; incremental scoring equals scoring from scratch under both policies; `pad` is as before."""
    from vlcdata.core.sampling import eval_indices, history_indices
    from vlcmodel.model.checkpoint import load_critic
    from vlcmodel.reward.online import EpisodeScorer, score_video_from_scratch

    idx, mask = history_indices(3, 12, "repeat")
    assert mask.all() and idx[0] == 0 and idx[-1] == 2 and sorted(set(idx.tolist())) == [0, 1, 2]
    assert all((a == b).all() for a, b in zip(history_indices(3, 12, "pad"), eval_indices(3, 12), strict=True))
    assert (history_indices(30, 12, "repeat")[0] == eval_indices(30, 12)[0]).all()  # long histories: unchanged
    critic = load_critic(str(critic_dir), device="cpu").eval()
    frames = np.random.default_rng(1).integers(0, 256, size=(15, 32, 32, 3), dtype=np.uint8)
    scores = {}
    for short in ("pad", "repeat"):
        scorer = EpisodeScorer(critic, "Reach the goal", max_steps=4, short_history=short)
        scores[short] = [scorer.add_frame(f) for f in frames]
        scratch = [score_video_from_scratch(critic, "Reach the goal", frames[: t + 1], short_history=short)
                   for t in range(len(frames))]
        np.testing.assert_allclose(scores[short], scratch, rtol=1e-4, atol=1e-5)  # fp32, batched vs one video
    assert max(abs(a - b) for a, b in zip(scores["pad"][1:11], scores["repeat"][1:11], strict=True)) > 1e-4
    np.testing.assert_allclose(scores["pad"][12:], scores["repeat"][12:], rtol=1e-5, atol=1e-6)
