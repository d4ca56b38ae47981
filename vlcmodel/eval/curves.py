"""Reward over time for example successful and unsuccessful episodes (the paper's qualitative figure).

The success is a run of Meta-World's scripted expert; each failure is the expert driven to a random wrong
target (as in `rank`), run for the same number of steps. Rewards are computed exactly as in RL
(`EpisodeScorer`: every frame of the history, 12-frame linspace, offset so r_1 = 0), then divided by the
peak of the success episode's reward so success and failure are comparable (as in the paper's figure).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlcdata.core.sampling import SHORT_HISTORY
from vlcdata.sim import metaworld as mw
from vlcmodel.eval.rank import WORKSPACE_HIGH, WORKSPACE_LOW, WrongTarget, rollout
from vlcmodel.reward.online import EpisodeScorer


def reward_curves(critic: Any, task: str, *, resolution: int, failures: int = 1, seed: int = 0,
                  max_steps: int = 200, max_draws: int = 20, caption: str | None = None,
                  short_history: str = SHORT_HISTORY) -> list[dict[str, Any]]:
    env = mw.make_env(task, seed)
    policy = mw.expert_policy(task)
    caption = caption or mw.caption(task)
    rng = np.random.default_rng([seed, 7])
    scene_seed, states, ok, length = 0, None, False, 0
    for draw in range(max_draws):  # the first ranking scene (as in `rank`) whose expert run succeeds
        scene_seed = mw.scene_seed(seed, task, mw.SceneStream.RANK, draw)
        states, ok, length = rollout(env, policy, task, scene_seed, None, max_steps)
        if ok:
            break
    runs: list[tuple[str, bool, list]] = [("success", ok, states)]
    for k in range(failures):
        for _ in range(max_draws):
            point = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
            fail, fail_ok, _ = rollout(env, WrongTarget(policy, "both", point), task, scene_seed, length - 1,
                                       max_steps)
            if not fail_ok:
                runs.append((f"failure {k + 1}", False, fail))
                break
    scorer = EpisodeScorer(critic, caption, max_steps=length + 1, short_history=short_history)
    episodes = []
    with mw.FrameRenderer(env, camera="corner", size=resolution) as renderer:
        for label, success, run in runs:
            scorer.reset()
            raw = [scorer.add_frame(renderer.render_state(s)) for s in run]
            rewards = [r - raw[1] for r in raw[1:]]  # one reward per step; r_1 = 0
            episodes.append({"label": label, "success": success, "scores": raw, "rewards": rewards})
    peak = max(abs(x) for x in episodes[0]["rewards"]) or 1.0
    for ep in episodes:
        ep["normalized"] = [r / peak for r in ep["rewards"]]
    return episodes
