"""Meta-World environments for the evaluations, on the simulator the generator uses (`vlcdata.sim.metaworld`).

Scene initialisations are seeded like the generated data (`scene_seed` + `seeded_task`, from the RL scene
stream, so SAC scenes are never the generated episodes' scenes), and frames are rendered by the same
`FrameRenderer`, so the critic sees RL frames that look like its training data. One render env per
process: the renderers share one GL context.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from vlcdata.core.errors import UserError  # noqa: E402
from vlcdata.sim import metaworld as mw  # noqa: E402

NUM_SCENES = 50  # like MT1: 50 scene initialisations per task, shared by training and evaluation


def caption_for(task: str) -> str:
    if task not in mw.task_catalog()["tasks"]:
        raise UserError(f"unknown Meta-World task {task!r} (names look like reach-v3)")
    return mw.caption(task)


def resolve_tasks(spec: str) -> list[str]:
    """'mw10' (a split of manifests/metaworld.json) or a comma-separated list of task names."""
    if spec in mw.task_catalog()["splits"]:
        return mw.resolve_tasks(None, spec)
    return mw.resolve_tasks(spec, None)


class SceneEnv:
    """A Meta-World task with `num_scenes` scene initialisations, one chosen at each reset.

    Scene k of a run with base seed b is `scene_seed(b, task, SceneStream.RL, k)`."""

    def __init__(self, task: str, base_seed: int, num_scenes: int = NUM_SCENES) -> None:
        caption_for(task)
        self.task = task
        self.base_seed = base_seed
        self.num_scenes = num_scenes
        self.env = mw.make_env(task, base_seed)
        self._tasks: dict[int, Any] = {}

    def scene_seed(self, scene: int) -> int:
        return mw.scene_seed(self.base_seed, self.task, mw.SceneStream.RL, scene)

    def set_scene(self, scene: int) -> None:
        if scene not in self._tasks:
            self._tasks[scene] = mw.seeded_task(self.env, self.task, self.scene_seed(scene))
        self.env.set_task(self._tasks[scene])

    def reset(self, scene: int) -> np.ndarray:
        self.set_scene(scene)
        obs, _ = self.env.reset()
        return obs


def frame_renderer(env: Any, size: int) -> Any:
    """A callable returning the corner camera's upright uint8 frame (size x size), as in the generated data."""
    return mw.FrameRenderer(env, camera="corner", size=size).render
