"""Meta-World episodes: scripted experts (successes) and noisy experts (failures), rendered upright.

Why it is built this way:
- Rendering is the whole cost (a physics step is ~0.25 ms, a 224px frame ~12-17 ms with the fast settings,
  ~125 ms as shipped), so an episode is simulated without rendering, the MuJoCo integration state of every
  step is kept, and only the K states chosen by `storage_indices` are restored and rendered.
- Seeds: `metaworld.MT1(task, seed=s)` + `env.set_task(...)` fixes the initial configuration bitwise
  (`gym.make` + `reset(seed=...)` does not). `make_env` is that recipe; the generator uses `seeded_task`,
  which builds the identical Task without MT1's 50-goal sampling (~0.5 s per seed; tested equal).
- GL: a render env garbage-collected after another created its GL context makes the new one render black,
  and two render envs in one process render through each other's context. So each process holds ONE GL
  context (made once, never freed) and every `FrameRenderer` renders through its own MjrContext in it,
  from its own scratch MjData, making the context current and binding its buffer at every frame.
  Every stored frame is still checked not to be all black.

Public API (also used by the evaluation code; keep stable): `make_env`, `expert_policy`, `FrameRenderer`,
`physics_state`, `task_catalog`, `resolve_tasks`, `caption`.
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must be set before mujoco is imported

import metaworld  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ML1_ARGS_KWARGS  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

import vlcdata  # noqa: E402
from vlcdata.episode import Episode, make_key  # noqa: E402
from vlcdata.errors import UserError  # noqa: E402
from vlcdata.sampling import storage_indices  # noqa: E402

warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # metaworld.policies, per action

CATALOG_PATH = Path(vlcdata.__file__).resolve().parents[1] / "manifests" / "metaworld.json"
FPS = 80.0  # SawyerXYZEnv.metadata["render_fps"]: frame_skip 5 x timestep 0.0025 s = 12.5 ms per step
EMBODIMENT = "sawyer"
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
ROTATED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})  # their image comes out rotated 180°
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # qpos, qvel, act, time, ctrl, mocap, warmstart, ...
KINDS = {"success": 1, "failure": 2}

SOURCE_INFO = {
    "url": "https://github.com/Farama-Foundation/Metaworld",
    "license": "MIT",
    "generator": "scripted expert policies (metaworld.policies); failures: expert actions replaced by uniform "
                 "random actions with probability `noise`, kept only if the run never succeeds",
    "citation": """@inproceedings{yu2019meta,
  title={Meta-World: A Benchmark and Evaluation for Multi-Task and Meta Reinforcement Learning},
  author={Yu, Tianhe and Quillen, Deirdre and He, Zhanpeng and Julian, Ryan and Hausman, Karol and
          Finn, Chelsea and Levine, Sergey},
  booktitle={Conference on Robot Learning (CoRL)},
  year={2019}
}""",
}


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
_WORKER: dict[str, Any] = {}  # this process's env + renderer, reused across units of the same task


def _gl_context() -> Any:
    """The process's one GL context: created on first use, never freed (freeing one breaks the others)."""
    global _GL_CONTEXT
    if _GL_CONTEXT is None:
        _GL_CONTEXT = mujoco.GLContext(640, 480)
        atexit.register(_release_gl)  # runs before mujoco's eglTerminate (registered earlier; atexit is LIFO)
    _GL_CONTEXT.make_current()
    return _GL_CONTEXT


def _release_gl() -> None:
    """At exit: free this process's renderer and GL context while the display is still alive."""
    global _GL_CONTEXT
    if "renderer" in _WORKER:
        _WORKER.pop("renderer").close()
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


# ---------------------------------------------------------------- simulation


@dataclass
class Rollout:
    """A simulated episode: step 0 is the reset state, step i the state after action i."""

    seed: int
    num_steps: int
    frame_steps: list[int]  # storage steps (storage_indices)
    states: list[np.ndarray]  # physics state at each storage step
    success_flags: list[int]  # the simulator's info["success"] at each storage step (0 at step 0)
    success_step: int | None  # first step whose success flag is 1

    @property
    def succeeded(self) -> bool:
        return self.success_step is not None


def simulate(env: Any, policy: Any, task: str, seed: int, *, noise: float, rng: np.random.Generator,
             max_actions: int, success_tail: int | None, frames: int) -> Rollout:
    """Run the (noisy) expert from the seeded initial configuration, without rendering.

    success_tail=None: run exactly max_actions steps (failures). Otherwise stop `success_tail` steps after
    the success flag first becomes 1, ending at the last step within that tail whose flag is still 1, so a
    stored success always ends in success.
    """
    env.set_task(seeded_task(env, task, seed))
    obs, _ = env.reset()
    states, flags = [physics_state(env)], [0]
    first: int | None = None
    for t in range(1, max_actions + 1):
        action = policy.get_action(obs)
        explore, random_action = rng.random(), rng.uniform(-1.0, 1.0, size=np.shape(action))
        if explore < noise:
            action = random_action
        obs, _, _, truncated, info = env.step(action)
        states.append(physics_state(env))
        flags.append(int(info["success"]))
        if first is None and flags[-1]:
            first = t
        if (first is not None and success_tail is not None and t - first >= success_tail) or truncated:
            break
    num_steps = len(states)
    if success_tail is not None and first is not None:
        num_steps = max(i for i in range(first, len(flags)) if flags[i]) + 1
    steps = [int(s) for s in storage_indices(num_steps, frames)]
    return Rollout(seed=seed, num_steps=num_steps, frame_steps=steps, states=[states[s] for s in steps],
                   success_flags=[flags[s] for s in steps], success_step=first)


# ---------------------------------------------------------------- work units


def _seed_sequence(base: int, task: str, kind: str, *ids: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([base, zlib.crc32(task.encode()), KINDS[kind], *ids])


def draw_seeds(base: int, task: str, kind: str, slot: int, attempt: int) -> tuple[int, np.random.Generator]:
    """(env seed, noise RNG) of one draw for an episode slot: independent of the other tasks in the job."""
    seq = _seed_sequence(base, task, kind, slot, attempt)
    return int(seq.generate_state(1)[0]), np.random.default_rng(seq)


def slot_splits(base: int, task: str, kind: str, n: int, val_fraction: float, split_name: str | None) -> list[str]:
    """Split of each episode slot: `split_name` for all, else a seeded round(n * val_fraction) go to val."""
    if split_name:
        return [split_name] * n
    n_val = int(round(n * val_fraction))
    val = set(np.random.default_rng(_seed_sequence(base, task, kind, 2**31 - 1)).permutation(n)[:n_val].tolist())
    return ["val" if i in val else "train" for i in range(n)]


def plan_units(tasks: list[str], successes: int, failures: int, config: dict[str, Any], *,
               val_fraction: float, split_name: str | None, per_unit: int) -> list[Any]:
    """Work units of at most `per_unit` episode slots of one (task, kind); payload = slots + generation config."""
    from vlcdata.executor import WorkUnit

    units = []
    for task in tasks:
        for kind, count in (("success", successes), ("failure", failures)):
            splits = slot_splits(config["seed"], task, kind, count, val_fraction, split_name)
            for start in range(0, count, per_unit):
                slots = [[s, splits[s]] for s in range(start, min(count, start + per_unit))]
                uid = f"{task}/{kind}/{start:04d}-{slots[-1][0]:04d}"
                units.append(WorkUnit(len(units), uid, {"task": task, "kind": kind, "slots": slots, **config}))
    return units


def _worker_env(task: str, camera: str, size: int, full_quality: bool) -> tuple[Any, FrameRenderer]:
    key = (task, camera, size, full_quality)
    if _WORKER.get("key") != key:
        if "renderer" in _WORKER:
            _WORKER.pop("renderer").close()
        env = _WORKER["env"] if _WORKER.get("task") == task else ALL_V3_ENVIRONMENTS[task]()
        _WORKER.update(key=key, task=task, env=env, renderer=FrameRenderer(env, camera, size, full_quality))
    return _WORKER["env"], _WORKER["renderer"]


def generate_episode(task: str, kind: str, slot: int, split: str, cfg: dict[str, Any],
                     env: Any, renderer: FrameRenderer) -> tuple[Episode | None, str]:
    """The episode of one slot: draw seeds until the run's outcome matches `kind` (at most max_draws)."""
    policy = expert_policy(task)
    success = kind == "success"
    noise = 0.0 if success else float(cfg["noise"])
    for attempt in range(cfg["max_draws"]):
        seed, rng = draw_seeds(cfg["seed"], task, kind, slot, attempt)
        roll = simulate(env, policy, task, seed, noise=noise, rng=rng,
                        max_actions=cfg["expert_max_steps"] if success else cfg["failure_steps"],
                        success_tail=cfg["success_tail"] if success else None, frames=cfg["frames"])
        if roll.succeeded != success:
            continue
        frames = np.stack([renderer.render_state(s) for s in roll.states])
        black = [step for step, f in zip(roll.frame_steps, frames, strict=True) if not f.any()]
        if black:
            return None, f"seed {seed}: all-black frame at step {black[0]} (GL context problem); not stored"
        episode = Episode(
            key=make_key("metaworld", "metaworld", split, f"{task}-{kind}-{seed}"),
            source="metaworld", dataset="metaworld", split=split,
            caption=caption(task) if success else None, success=success, task=task, frames=frames,
            frame_steps=roll.frame_steps, num_steps=roll.num_steps, fps=FPS, embodiment=EMBODIMENT,
            camera=renderer.camera,
            extra={"seed": seed, "slot": slot, "attempt": attempt, "kind": kind, "noise": noise,
                   "policy": type(policy).__name__, "success_step": roll.success_step,
                   "success_at_frames": roll.success_flags, "full_quality": renderer.full_quality},
        )
        return episode, ""
    wanted = "successful expert run" if success else f"failing run at noise {noise:g}"
    return None, f"no {wanted} in {cfg['max_draws']} seed draws (--max-draws)"


def unit_fn(unit: Any, writer: Any) -> None:
    """Executor entry point: generate the unit's episode slots of one (task, kind)."""
    cfg = unit.payload
    task, kind = cfg["task"], cfg["kind"]
    env, renderer = _worker_env(task, cfg["camera"], cfg["resolution"], cfg["full_quality"])
    for slot, split in cfg["slots"]:
        episode, reason = generate_episode(task, kind, slot, split, cfg, env, renderer)
        if episode is None:
            writer.reject(f"{task}/{kind}/slot{slot}", reason)
        else:
            writer.add(episode)
