"""Meta-World environments for the evaluations, on the generator's shared helpers (`vlcdata.sources.metaworld`).

Scene initialisations are seeded exactly like the generated data (`seeded_task`), and frames are rendered
by the same `FrameRenderer`, so the critic sees RL frames that look like its training data. One render env
per process: the helpers share one GL context.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from vlcdata.errors import UserError  # noqa: E402
from vlcdata.sources import metaworld as mw  # noqa: E402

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
    """A Meta-World task whose scene initialisation (seed `base + scene`) is chosen at each reset."""

    def __init__(self, task: str, base_seed: int, num_scenes: int = NUM_SCENES) -> None:
        caption_for(task)
        self.task = task
        self.base_seed = base_seed
        self.num_scenes = num_scenes
        self.env = mw.make_env(task, base_seed)
        self._tasks: dict[int, Any] = {}

    def scene_seed(self, scene: int) -> int:
        return self.base_seed * 1000 + scene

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
