"""Model-based evaluation (paper, Table "Model-based experiment"): pick the successful execution out of 6.

Per task and scene initialisation: one successful run of Meta-World's scripted expert, and 5 unsuccessful
runs in which the expert's primitives are driven to randomly sampled wrong targets — the expert reads its
targets (object and goal positions) from the observation, so we overwrite them with a random point of the
workspace, fixed for the run. All six runs have the same length (the success run's: until its success flag
plus a short tail). The critic scores the 12-frame linspace of each run with the task's caption; the
initialisation counts as correct when the success scores strictly highest (a tie is wrong). The motion rule
(`vlcmodel.eval.baselines`) scores the same rendered frames, so the two rows see identical videos.

Tasks needing two primitives get two columns, as in the paper: "(Grasp)" perturbs only the object the
expert grasps, "(Goal)" only the place it moves the object to. Other tasks perturb both.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlcdata.core import sampling
from vlcdata.sim import metaworld as mw
from vlcmodel.eval.baselines import MOTION_NAME, motion_score
from vlcmodel.model.preprocess import pixels_from_uint8, resize_crop_uint8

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


def scene_seed(seed: int, task: str, init: int) -> int:
    """The env seed of scene initialisation `init` of a rank run with `seed` (the simulator's rank stream)."""
    return mw.scene_seed(seed, task, mw.SceneStream.RANK, init)


@torch.inference_mode()
def _final_scores(critic: Any, caption: str, videos: list[np.ndarray], mask: np.ndarray) -> np.ndarray:
    """Critic's final score of each (already resized) uint8 video, at its last valid frame."""
    pixels = torch.stack([pixels_from_uint8(torch.from_numpy(v)) for v in videos]).to(critic.device)
    feats = critic.encode_frames(pixels)  # [6, n, D]
    text = critic.encode_text([caption]).expand(len(videos), -1)
    valid = torch.from_numpy(mask)[None].expand(len(videos), -1).to(critic.device)
    scores = critic.score_features(text, feats, valid)
    return scores[:, int(mask.sum()) - 1].float().cpu().numpy()


def _row(col: Column, used: int, skipped: int, correct: int, margins: list[float]) -> dict[str, Any]:
    return {"task": col.task, "mode": col.mode, "label": col.label, "inits": used, "skipped": skipped,
            "accuracy": correct / used if used else None, "mean_margin": float(np.mean(margins)) if margins else None}


def column_videos(col: Column, *, inits: int, resolution: int, frames: int, max_steps: int = 200,
                  failures: int = 5, max_draws: int = 20, seed: int = 0,
                  progress: Any = None) -> Iterator[tuple[list[np.ndarray], np.ndarray] | None]:
    """Per scene initialisation: the rendered runs (the success first, uint8 [frames, S, S, 3] at `resolution`)
    and their frame mask, or None where the init is skipped (the expert fails, or too few failing draws).

    Rendering is most of an evaluation's cost; `evaluate_column` scores these, and so may a caller that keeps
    them to score several critics on identical videos."""
    env = mw.make_env(col.task, seed)
    policy = mw.expert_policy(col.task)
    rng = np.random.default_rng([seed, inits, *col.task.encode(), len(col.mode)])
    with mw.FrameRenderer(env, camera="corner", size=resolution) as renderer:
        for init in range(inits):
            if progress is not None:
                progress.update(1)
            scene = scene_seed(seed, col.task, init)
            states, ok, length = rollout(env, policy, col.task, scene, None, max_steps)
            if not ok:
                yield None
                continue
            idx, mask = sampling.eval_indices(length, frames)
            runs = [states]
            for _ in range(failures):
                for _draw in range(max_draws):
                    point = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
                    fail_states, fail_ok, _ = rollout(env, WrongTarget(policy, col.mode, point), col.task,
                                                       scene, length - 1, max_steps)
                    if not fail_ok:
                        runs.append(fail_states)
                        break
            if len(runs) < failures + 1:
                yield None
                continue
            yield [np.stack([renderer.render_state(r[i]) for i in idx]) for r in runs], mask


def score_column(critic: Any, col: Column,
                 inits: Iterable[tuple[list[np.ndarray], np.ndarray] | None]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Rows of the critic and of the motion rule over rendered inits (`column_videos`): a scorer is right when the
    success scores strictly highest."""
    caption = mw.caption(col.task)
    used, skipped = 0, 0
    correct = {"critic": 0, "motion": 0}
    margins: dict[str, list[float]] = {"critic": [], "motion": []}
    for item in inits:
        if item is None:
            skipped += 1
            continue
        rendered, mask = item
        # the critic and the motion rule see the same frames, at the critic's input size
        videos = [resize_crop_uint8(v, critic.image_size) for v in rendered]
        scores = {"critic": _final_scores(critic, caption, videos, mask),
                  "motion": np.array([motion_score(v, mask) for v in videos])}
        used += 1
        for name, s in scores.items():
            correct[name] += int(s[0] > s[1:].max())
            margins[name].append(float(s[0] - s[1:].max()))
    return (_row(col, used, skipped, correct["critic"], margins["critic"]),
            _row(col, used, skipped, correct["motion"], margins["motion"]))


def evaluate_column(critic: Any, col: Column, *, inits: int, resolution: int, max_steps: int = 200,
                    failures: int = 5, max_draws: int = 20, seed: int = 0,
                    progress: Any = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Rows of the critic and of the motion rule for one column, over `inits` scene initialisations.

    Inits whose expert fails (or with too few failing draws) are skipped. Both scorers judge the same
    rendered videos; a scorer is right when the success scores strictly highest.
    """
    videos = column_videos(col, inits=inits, resolution=resolution, frames=critic.config.max_frames,
                           max_steps=max_steps, failures=failures, max_draws=max_draws, seed=seed, progress=progress)
    return score_column(critic, col, videos)


def mean_accuracy(rows: list[dict[str, Any]]) -> float | None:
    accs = [r["accuracy"] for r in rows if r["accuracy"] is not None]
    return float(np.mean(accs)) if accs else None


def _pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.0f}"


def format_table(rows: list[dict[str, Any]], motion_rows: list[dict[str, Any]], chance: float,
                 paper: dict[str, Any] | None = None, name: str = "VLC") -> str:
    """Tasks as columns, mean last (the paper's layout): the critic, the motion rule, chance, the paper's rows."""
    def line(label: str, cells: list[float | None], mean: float | None, bold: bool = False) -> str:
        m = _pct(mean)
        return f"| {label} | " + " | ".join(_pct(c) for c in cells) + f" | {f'**{m}**' if bold and m else m} |"

    lines = ["| | " + " | ".join(r["label"] for r in rows) + " | Mean |", "| --- |" + " ---: |" * (len(rows) + 1),
             line(name, [r["accuracy"] for r in rows], mean_accuracy(rows), bold=True),
             line(MOTION_NAME, [r["accuracy"] for r in motion_rows], mean_accuracy(motion_rows)),
             line(f"chance (1 of {round(1 / chance)})", [chance] * len(rows), chance)]
    for p in (paper or {}).get("rows", []):
        lines.append(line(f"{p['name']} (paper)", [p["accuracy"][r["label"]] for r in rows], p["mean"]))
    notes = [f"inits used per column: {', '.join(str(r['inits']) for r in rows)}"]
    if paper:
        tail = "" if all(p["mean_is_reported"] for p in paper["rows"]) else "; their Mean is over the columns shown"
        notes.append(f"(paper) rows: {paper['source']}{tail}.")
    return "\n".join(lines + [""] + notes)
