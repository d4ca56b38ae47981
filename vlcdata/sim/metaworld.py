"""Meta-World as a simulator: seeded scenes, scripted experts, the frame renderer, the GL context, captions.

Used by the generator (`vlcdata.sources.metaworld`) and by the evaluators (`vlcmodel.eval`), so RL and
ranking frames look exactly like the training data and every scene is seeded the same way.

Why it is built this way:
- Seeds: `metaworld.MT1(task, seed=s)` + `env.set_task(...)` fixes the initial configuration bitwise
  (`gym.make` + `reset(seed=...)` does not). `make_env` is that recipe; `seeded_task` builds the identical
  Task on an existing env without MT1's 50-goal sampling (~0.5 s per seed; tested equal).
- Scene seeds: `scene_seed(base, task, stream, *ids)` is the one function that turns a run's base seed
  into the env seed of one scene. Each purpose draws from its own `SceneStream` (generated successes,
  generated failures, SAC scenes, ranking scenes), so the scenes of one purpose never repeat another's and
  adding a task or an episode never moves the others.
- Rendering is the whole cost of a frame (a physics step is ~0.25 ms, a 224px frame ~12-17 ms with the fast
  settings, ~125 ms as shipped); `physics_state` captures a step so it can be rendered later, exactly.
- GL: a render env garbage-collected after another created its GL context makes the new one render black,
  and two render envs in one process render through each other's context. So each process holds ONE GL
  context (made once, never freed) and every `FrameRenderer` renders through its own MjrContext in it,
  from its own scratch MjData, making the context current and binding its buffer at every frame.
"""

from __future__ import annotations

import atexit
import enum
import functools
import json
import os
import warnings
import weakref
import zlib
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must be set before mujoco is imported

import metaworld  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ML1_ARGS_KWARGS  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

from vlcdata import MANIFESTS_DIR  # noqa: E402
from vlcdata.core.errors import UserError  # noqa: E402

warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # metaworld.policies, per action

CATALOG_PATH = MANIFESTS_DIR / "metaworld.json"
FPS = 80.0  # SawyerXYZEnv.metadata["render_fps"]: frame_skip 5 x timestep 0.0025 s = 12.5 ms per step
EMBODIMENT = "sawyer"
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
ROTATED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})  # their image comes out rotated 180°
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # qpos, qvel, act, time, ctrl, mocap, warmstart, ...


# ---------------------------------------------------------------- scene seeds


class SceneStream(enum.IntEnum):
    """Who draws a scene: each purpose has its own stream of scene seeds (values are part of the seeds)."""

    SUCCESS = 1  # generated expert successes (vlcdata generate metaworld)
    FAILURE = 2  # generated noisy-expert failures
    RL = 3  # SAC training and evaluation scenes (vlcmodel eval sac)
    RANK = 4  # model-based ranking and reward curves (vlcmodel eval rank / curves)


def scene_sequence(base: int, task: str, stream: int, *ids: int) -> np.random.SeedSequence:
    """The seed sequence of one draw: (base seed, task, stream, ids) hashed together, so draws are
    independent across tasks, streams and ids, and stable when other tasks or episodes are added."""
    return np.random.SeedSequence([base, zlib.crc32(task.encode()), int(stream), *ids])


def scene_seed(base: int, task: str, stream: int, *ids: int) -> int:
    """The env seed (for `make_env` / `seeded_task`) of one scene: the first word of its `scene_sequence`."""
    return int(scene_sequence(base, task, stream, *ids).generate_state(1)[0])


# ---------------------------------------------------------------- tasks and captions


@functools.cache
def task_catalog() -> dict[str, Any]:
    """manifests/metaworld.json: {tasks: {name: {caption}}, splits: {mw50, mw40, mw10: [names]}}."""
    return json.loads(CATALOG_PATH.read_text())


def caption(task: str) -> str:
    return task_catalog()["tasks"][task]["caption"]


def resolve_tasks(tasks: str | None, split: str | None) -> list[str]:
    """Task names from `--tasks all|a,b,...` or `--split mw50|mw40|mw10`; UserError on anything unknown."""
    catalog = task_catalog()
    if tasks and split:
        raise UserError("give --tasks or --split, not both")
    if split:
        if split not in catalog["splits"]:
            raise UserError(f"unknown --split {split!r}; choose one of {', '.join(sorted(catalog['splits']))}")
        return list(catalog["splits"][split])
    if tasks is None or tasks.strip() in ("", "all"):
        return sorted(catalog["tasks"])
    names: list[str] = []
    for raw in tasks.split(","):
        name = raw.strip()
        if name and not name.endswith("-v3") and f"{name}-v3" in catalog["tasks"]:
            name = f"{name}-v3"  # "reach" means reach-v3
        if name and name not in names:
            names.append(name)
    unknown = [n for n in names if n not in catalog["tasks"]]
    if unknown:
        raise UserError(f"unknown Meta-World task(s): {', '.join(unknown)} (names look like reach-v3; "
                        f"--tasks all lists {len(catalog['tasks'])})")
    if not names:
        raise UserError("--tasks is empty")
    return names


# ---------------------------------------------------------------- envs and experts


def make_env(task: str, seed: int) -> Any:
    """A Meta-World V3 env of `task` whose initial configuration is fixed by `seed` (call `env.reset()` next).

    The MT1 + set_task recipe: bitwise reproducible for a seed, unlike gym.make + reset(seed=...).
    """
    mt1 = metaworld.MT1(task, seed=seed)
    env = mt1.train_classes[task]()
    env.set_task(mt1.train_tasks[0])
    return env


def seeded_task(env: Any, task: str, seed: int) -> Any:
    """The Task that `metaworld.MT1(task, seed=seed).train_tasks[0]` is, built on an existing env of `task`.

    MT1 seeds numpy's global RNG and keeps the rand_vec of a fresh env's first reset (then samples 49 more
    goals, ~0.5 s, that we never use). A reset with an unfrozen rand_vec draws the same numbers from the same
    global seed on any env of the class; numpy's global state is restored afterwards. Relies on
    metaworld 3.1.1 internals; `tests/test_metaworld.py` checks it against MT1.
    """
    kwargs = dict(ML1_ARGS_KWARGS[task]["kwargs"])
    del kwargs["task_id"]
    saved = np.random.get_state()
    try:
        np.random.seed(seed)
        env._freeze_rand_vec = False
        env._set_task_called = True
        env._set_task_inner(**kwargs)
        env.reset()
        rand_vec = env._last_rand_vec
    finally:
        np.random.set_state(saved)
    kwargs.update(rand_vec=rand_vec, env_cls=type(env))
    kwargs.update(metaworld._MT_OVERRIDE)
    return metaworld._encode_task(task, kwargs)


def task_env(task: str) -> Any:
    """A fresh env of `task`'s class, unseeded: give it a scene with `env.set_task(seeded_task(...))`."""
    return ALL_V3_ENVIRONMENTS[task]()


def expert_policy(task: str) -> Any:
    """The scripted expert of `task` (`metaworld.policies`); `.get_action(obs)` -> action in [-1, 1]^4."""
    try:
        return ENV_POLICY_MAP[task]()
    except KeyError:
        raise UserError(f"no scripted expert for Meta-World task {task!r}") from None


def physics_state(env: Any) -> np.ndarray:
    """The env's full integration state (mjSTATE_INTEGRATION); restoring it reproduces the frame exactly."""
    state = np.empty(mujoco.mj_stateSize(env.model, STATE_SPEC))
    mujoco.mj_getState(env.model, env.data, state, STATE_SPEC)
    return state


# ---------------------------------------------------------------- rendering

_GL_CONTEXT: Any = None
_RENDERERS: weakref.WeakSet = weakref.WeakSet()  # live renderers, closed at exit before the context goes


def _gl_context() -> Any:
    """The process's one GL context: created on first use, never freed (freeing one breaks the others)."""
    global _GL_CONTEXT
    if _GL_CONTEXT is None:
        _GL_CONTEXT = mujoco.GLContext(640, 480)
        atexit.register(_release_gl)  # runs before mujoco's eglTerminate (registered earlier; atexit is LIFO)
    _GL_CONTEXT.make_current()
    return _GL_CONTEXT


def _release_gl() -> None:
    """At exit: free this process's renderers and GL context while the display is still alive."""
    global _GL_CONTEXT
    for renderer in list(_RENDERERS):
        renderer.close()
    if _GL_CONTEXT is not None:
        _GL_CONTEXT.free()
        _GL_CONTEXT = None


class FrameRenderer:
    """Renders one fixed camera of a Meta-World env upright, size x size, uint8 RGB.

    Fast quality by default (no multisampling, shadows or reflections: ~7x faster than as shipped);
    `full_quality=True` keeps the model's shipped settings. Rendering never touches the env: the state is
    copied into a scratch MjData and `mj_forward` makes its kinematics consistent (after `mj_step` the
    env's body poses lag its qpos by a substep), so `render()` during a rollout equals `render_state()`
    of the same step restored later.
    """

    def __init__(self, env: Any, camera: str = "corner", size: int = 224, full_quality: bool = False) -> None:
        model = env.model
        self.env, self.model, self.camera, self.size = env, model, camera, int(size)
        self.full_quality = full_quality
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise UserError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)}")
        _gl_context()
        vis = model.vis
        vis.global_.offwidth = max(vis.global_.offwidth, self.size)
        vis.global_.offheight = max(vis.global_.offheight, self.size)
        shipped_samples = vis.quality.offsamples
        if not full_quality:
            vis.quality.offsamples = 0
        try:
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        finally:
            vis.quality.offsamples = shipped_samples  # the MjrContext has read it; leave the model as shipped
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        if not full_quality:
            self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        self._option = mujoco.MjvOption()
        self._data = mujoco.MjData(model)
        self._rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._pixels = np.empty((self.size, self.size, 3), dtype=np.uint8)
        self._rotated = camera in ROTATED_CAMERAS
        _RENDERERS.add(self)

    def render(self) -> np.ndarray:
        """The env's current state, as a new uint8 H x W x 3 array."""
        return self.render_state(physics_state(self.env))

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """A state from `physics_state` (of this env's task), as a new uint8 H x W x 3 array."""
        if self._context is None:
            raise RuntimeError("FrameRenderer is closed")
        mujoco.mj_setState(self.model, self._data, state, STATE_SPEC)
        mujoco.mj_forward(self.model, self._data)
        _gl_context()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        mujoco.mjv_updateScene(self.model, self._data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._context)
        # readPixels is bottom-up: flip rows for an ordinary camera; the corner cameras are mounted upside
        # down, so their upright image is the bottom-up buffer mirrored left-right (a 180° rotation).
        image = self._pixels[:, ::-1] if self._rotated else self._pixels[::-1]
        return np.ascontiguousarray(image)

    def close(self) -> None:
        """Free the GL objects now (inside the shared context) rather than at garbage collection."""
        if self._context is not None:
            _gl_context()
            self._context.free()
            self._context = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


