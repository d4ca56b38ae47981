"""Meta-World episodes generated in simulation: scripted experts (successes), noisy experts (failures).

The simulator (envs, seeded scenes, experts, renderer, captions) is `vlcdata.sim.metaworld`; this module
only decides which episodes to generate and how to store them:
- Rendering is the whole cost, so an episode is simulated without rendering, the MuJoCo integration state
  of every step is kept, and only the K states chosen by `storage_indices` are restored and rendered.
- Seeds: each episode slot of a (task, kind) draws env seeds from the scene stream of its kind
  (`sim.scene_seed`, streams SUCCESS / FAILURE) until the run's outcome matches the kind, so an episode's
  scene depends only on (base seed, task, kind, slot), never on the other tasks of the job.
- Every stored frame is checked not to be all black (the GL failure mode).
- Each stored frame keeps the action taken at its step (the expert's, or the random one a noisy expert
  took; at the episode's last state, the one it would take next) and the env observation there (39-d:
  hand, gripper, objects, goal) as the state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlcdata.core.episode import Episode, make_key
from vlcdata.core.sampling import storage_indices
from vlcdata.pipeline.units import UnitWriter, WorkUnit
from vlcdata.sim import metaworld as sim
from vlcdata.sources.settings import MetaWorldSettings

KINDS = {"success": sim.SceneStream.SUCCESS, "failure": sim.SceneStream.FAILURE}
SPLIT_STREAM = 2**31 - 1  # the id of the draw that assigns a (task, kind)'s slots to splits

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
    actions: np.ndarray  # float32 [K, 4]: the action taken at each storage step (clipped to [-1, 1])
    observations: np.ndarray  # float32 [K, 39]: the env observation at each storage step (the policy's input)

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
    env.set_task(sim.seeded_task(env, task, seed))
    obs, _ = env.reset()
    states, flags, observations, actions = [sim.physics_state(env)], [0], [obs], []

    def act(obs: np.ndarray) -> np.ndarray:
        action = policy.get_action(obs)
        explore, random_action = rng.random(), rng.uniform(-1.0, 1.0, size=np.shape(action))
        return random_action if explore < noise else action

    first: int | None = None
    for t in range(1, max_actions + 1):
        action = act(obs)
        actions.append(action)
        obs, _, _, truncated, info = env.step(action)
        states.append(sim.physics_state(env))
        observations.append(obs)
        flags.append(int(info["success"]))
        if first is None and flags[-1]:
            first = t
        if (first is not None and success_tail is not None and t - first >= success_tail) or truncated:
            break
    num_steps = len(states)
    if success_tail is not None and first is not None:
        num_steps = max(i for i in range(first, len(flags)) if flags[i]) + 1
    steps = [int(s) for s in storage_indices(num_steps, frames)]
    if len(actions) < num_steps:  # the last state: the action the (noisy) expert takes there, not applied
        actions.append(act(obs))
    return Rollout(seed=seed, num_steps=num_steps, frame_steps=steps, states=[states[s] for s in steps],
                   success_flags=[flags[s] for s in steps], success_step=first,
                   actions=np.clip(np.asarray([actions[s] for s in steps], np.float32), -1.0, 1.0),
                   observations=np.asarray([observations[s] for s in steps], np.float32))


# ---------------------------------------------------------------- work units


def draw_seeds(base: int, task: str, kind: str, slot: int, attempt: int) -> tuple[int, np.random.Generator]:
    """(env seed, noise RNG) of one draw for an episode slot: independent of the other tasks in the job."""
    seq = sim.scene_sequence(base, task, KINDS[kind], slot, attempt)
    return sim.scene_seed(base, task, KINDS[kind], slot, attempt), np.random.default_rng(seq)


def slot_splits(base: int, task: str, kind: str, n: int, val_fraction: float, split_name: str | None) -> list[str]:
    """Split of each episode slot: `split_name` for all, else a seeded round(n * val_fraction) go to val."""
    if split_name:
        return [split_name] * n
    n_val = int(round(n * val_fraction))
    rng = np.random.default_rng(sim.scene_sequence(base, task, KINDS[kind], SPLIT_STREAM))
    val = set(rng.permutation(n)[:n_val].tolist())
    return ["val" if i in val else "train" for i in range(n)]


_WORKER: dict[str, Any] = {}  # this process's env + renderer, reused across units of the same task


def _worker_env(task: str, camera: str, size: int, full_quality: bool) -> tuple[Any, sim.FrameRenderer]:
    key = (task, camera, size, full_quality)
    if _WORKER.get("key") != key:
        if "renderer" in _WORKER:
            _WORKER.pop("renderer").close()
        env = _WORKER["env"] if _WORKER.get("task") == task else sim.task_env(task)
        _WORKER.update(key=key, task=task, env=env, renderer=sim.FrameRenderer(env, camera, size, full_quality))
    return _WORKER["env"], _WORKER["renderer"]


def generate_episode(task: str, kind: str, slot: int, split: str, cfg: MetaWorldSettings,
                     env: Any, renderer: sim.FrameRenderer) -> tuple[Episode | None, str]:
    """The episode of one slot: draw seeds until the run's outcome matches `kind` (at most max_draws)."""
    policy = sim.expert_policy(task)
    success = kind == "success"
    noise = 0.0 if success else float(cfg.noise)
    for attempt in range(cfg.max_draws):
        seed, rng = draw_seeds(cfg.seed, task, kind, slot, attempt)
        roll = simulate(env, policy, task, seed, noise=noise, rng=rng,
                        max_actions=cfg.expert_max_steps if success else cfg.failure_steps,
                        success_tail=cfg.success_tail if success else None, frames=cfg.frames)
        if roll.succeeded != success:
            continue
        frames = np.stack([renderer.render_state(s) for s in roll.states])
        black = [step for step, f in zip(roll.frame_steps, frames, strict=True) if not f.any()]
        if black:
            return None, f"seed {seed}: all-black frame at step {black[0]} (GL context problem); not stored"
        episode = Episode(
            key=make_key("metaworld", "metaworld", split, f"{task}-{kind}-{seed}"),
            source="metaworld", dataset="metaworld", split=split,
            caption=sim.caption(task) if success else None, success=success, task=task, frames=frames,
            frame_steps=roll.frame_steps, num_steps=roll.num_steps, fps=sim.FPS, embodiment=sim.EMBODIMENT,
            camera=renderer.camera,
            extra={"seed": seed, "slot": slot, "attempt": attempt, "kind": kind, "noise": noise,
                   "policy": type(policy).__name__, "success_step": roll.success_step,
                   "success_at_frames": roll.success_flags, "full_quality": renderer.full_quality},
            action=roll.actions, state=roll.observations,
        )
        return episode, ""
    wanted = "successful expert run" if success else f"failing run at noise {noise:g}"
    return None, f"no {wanted} in {cfg.max_draws} seed draws (--max-draws)"


@dataclass(frozen=True)
class MetaWorldSource:
    """Episode slots of each task in `settings.task_names` and kind, `episodes_per_unit` slots a unit; the
    generation settings (`settings.unit_config()`: seed, noise, frames, camera, ...) go into every unit's
    payload too, so a unit is fully described by its payload."""

    settings: MetaWorldSettings
    name: str = "metaworld"

    def plan(self) -> list[WorkUnit]:
        s, units = self.settings, []
        for task in s.task_names or ():
            for kind, count in (("success", s.successes), ("failure", s.failures)):
                splits = slot_splits(s.seed, task, kind, count, s.val_fraction, s.split_name)
                for start in range(0, count, s.episodes_per_unit):
                    slots = [[i, splits[i]] for i in range(start, min(count, start + s.episodes_per_unit))]
                    uid = f"{task}/{kind}/{start:04d}-{slots[-1][0]:04d}"
                    units.append(WorkUnit(len(units), uid,
                                          {"task": task, "kind": kind, "slots": slots, **s.unit_config()}))
        return units

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        """Generate the unit's episode slots of one (task, kind); a slot with no matching run is rejected."""
        p, cfg = unit.payload, self.settings
        task, kind = p["task"], p["kind"]
        env, renderer = _worker_env(task, cfg.camera, cfg.resolution, cfg.full_quality)
        for slot, split in p["slots"]:
            episode, reason = generate_episode(task, kind, slot, split, cfg, env, renderer)
            if episode is None:
                writer.reject(f"{task}/{kind}/slot{slot}", reason)
            else:
                writer.add(episode)

