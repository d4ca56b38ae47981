"""Model-based evaluation (paper, Table "Model-based experiment"): pick the successful execution out of 6.

Per task and scene initialisation: one successful run of Meta-World's scripted expert, and 5 unsuccessful
runs in which the expert's primitives are driven to randomly sampled wrong targets — the expert reads its
targets (object and goal positions) from the observation, so we overwrite them with a random point of the
workspace, fixed for the run. All six runs have the same length (the success run's: until its success flag
plus a short tail). The critic scores the 12-frame linspace of each run with the task's caption; the
initialisation counts as correct when the success scores strictly highest.

Tasks needing two primitives get two columns, as in the paper: "(Grasp)" perturbs only the object the
expert grasps, "(Goal)" only the place it moves the object to. Other tasks perturb both.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlcdata import sampling
from vlcdata.sim import metaworld as mw
from vlcmodel.preprocess import frames_to_pixels

OBJECT = (slice(4, 7), slice(22, 25))  # current and previous-frame position of the first object
GOAL = (slice(36, 39),)
TWO_PRIMITIVES = {"assembly-v3", "pick-out-of-hole-v3"}
WORKSPACE_LOW = np.array([-0.3, 0.4, 0.05])
WORKSPACE_HIGH = np.array([0.3, 0.9, 0.3])
SUCCESS_TAIL = 10


@dataclass(frozen=True)
class Column:
    task: str
    mode: str  # "both", "object" (grasp primitive) or "goal"

    @property
    def label(self) -> str:
        name = self.task.removesuffix("-v3")
        return {"object": f"{name} (grasp)", "goal": f"{name} (goal)"}.get(self.mode, name)


def columns_for(tasks: list[str]) -> list[Column]:
    cols = []
    for t in tasks:
        cols += [Column(t, "object"), Column(t, "goal")] if t in TWO_PRIMITIVES else [Column(t, "both")]
    return cols


class WrongTarget:
    """The expert policy reading a falsified observation: chosen target positions replaced by `point`."""

    def __init__(self, policy: Any, mode: str, point: np.ndarray) -> None:
        self.policy, self.point = policy, point
        self.slices = {"object": OBJECT, "goal": GOAL, "both": OBJECT + GOAL}[mode]
        self.mode = mode

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        fake = np.array(obs, dtype=np.float64, copy=True)
        for s in self.slices:
            if s in GOAL:
                fake[s] = self.point
            else:
                fake[s] = [self.point[0], self.point[1], obs[s][2]]  # objects stay at their height
        return self.policy.get_action(fake)


def rollout(env: Any, policy: Any, task: str, seed: int, steps: int | None, max_steps: int) -> tuple[list, bool, int]:
    """Physics states of every step (0 = reset), whether it ever succeeded, and its length.

    steps=None: run until success + SUCCESS_TAIL (at most max_steps); else exactly `steps` actions.
    """
    env.set_task(mw.seeded_task(env, task, seed))
    obs, _ = env.reset()
    states = [mw.physics_state(env)]
    first = None
    horizon = steps if steps is not None else max_steps
    for t in range(1, horizon + 1):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn when their P-controller saturates
            action = policy.get_action(obs)
        obs, _, _, _, info = env.step(np.clip(action, -1.0, 1.0))
        states.append(mw.physics_state(env))
        if first is None and info.get("success"):
            first = t
        if steps is None and first is not None and t - first >= SUCCESS_TAIL:
            break
    return states, first is not None, len(states)


@torch.inference_mode()
def _final_scores(critic: Any, caption: str, videos: list[np.ndarray]) -> np.ndarray:
    pixels = torch.stack([frames_to_pixels(v, critic.image_size) for v in videos]).to(critic.device)
    feats = critic.encode_frames(pixels)  # [6, n, D]
    text = critic.encode_text([caption]).expand(len(videos), -1)
    return critic.score_features(text, feats)[:, -1].float().cpu().numpy()


def evaluate_column(critic: Any, col: Column, *, inits: int, resolution: int, max_steps: int = 200,
                    failures: int = 5, max_draws: int = 20, seed: int = 0, progress: Any = None) -> dict[str, Any]:
    """Accuracy of one column over `inits` scene initialisations (inits whose expert fails are skipped)."""
    env = mw.make_env(col.task, seed)
    policy = mw.expert_policy(col.task)
    caption = mw.caption(col.task)
    rng = np.random.default_rng([seed, inits, *col.task.encode(), len(col.mode)])
    correct, used, skipped, margins = 0, 0, 0, []
    n = critic.config.max_frames
    with mw.FrameRenderer(env, camera="corner", size=resolution) as renderer:
        for init in range(inits):
            scene_seed = mw.scene_seed(seed, col.task, mw.SceneStream.RANK, init)
            states, ok, length = rollout(env, policy, col.task, scene_seed, None, max_steps)
            if not ok:
                skipped += 1
                if progress is not None:
                    progress.update(1)
                continue
            idx, _ = sampling.eval_indices(length, n)
            runs = [states]
            for _ in range(failures):
                for _draw in range(max_draws):
                    point = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
                    fail_states, fail_ok, _ = rollout(env, WrongTarget(policy, col.mode, point), col.task,
                                                       scene_seed, length - 1, max_steps)
                    if not fail_ok:
                        runs.append(fail_states)
                        break
            if len(runs) < failures + 1:
                skipped += 1
                if progress is not None:
                    progress.update(1)
                continue
            videos = [np.stack([renderer.render_state(r[i]) for i in idx]) for r in runs]
            scores = _final_scores(critic, caption, videos)
            used += 1
            correct += int(scores[0] > scores[1:].max())
            margins.append(float(scores[0] - scores[1:].max()))
            if progress is not None:
                progress.update(1)
    return {"task": col.task, "mode": col.mode, "label": col.label, "inits": used, "skipped": skipped,
            "accuracy": correct / used if used else None, "mean_margin": float(np.mean(margins)) if margins else None}


def format_table(rows: list[dict[str, Any]], name: str = "VLC") -> str:
    """Tasks as columns, one row for the critic, mean last (the paper's layout)."""
    accs = [r["accuracy"] for r in rows if r["accuracy"] is not None]
    mean = float(np.mean(accs)) if accs else None

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.0f}"

    head = "| | " + " | ".join(r["label"] for r in rows) + " | Mean |"
    sep = "| --- |" + " ---: |" * (len(rows) + 1)
    body = f"| {name} | " + " | ".join(pct(r["accuracy"]) for r in rows) + f" | **{pct(mean)}** |"
    return "\n".join([head, sep, body])
