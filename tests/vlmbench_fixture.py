"""Build small VLMbench-layout datasets for tests: PNGs with known colours, pickled stand-in Demos.

The pickles are made from classes with RLBench's/VLMbench's own module and class names
(`amsolver.demo.Demo`, `amsolver.backend.observation.Observation`, or the `rlbench.*` spellings), so
they reference exactly the globals a real `low_dim_obs.pkl` does. The fake modules exist in
`sys.modules` only while pickling.

Frame colour encodes (episode code, step, camera): R = 10 * code, G = 8 * step + 4, B = camera value,
so a test can tell after a JPEG round trip which episode, step and camera a stored frame came from.
"""

from __future__ import annotations

import os
import pickle
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

CAMERA_BLUE = {"front": 200, "wrist": 40, "left_shoulder": 90, "right_shoulder": 120, "overhead": 160}
NATIVE_SIZE = 24


def colour(code: int, step: int, camera: str = "front") -> tuple[int, int, int]:
    return (10 * code) % 256, 8 * step + 4, CAMERA_BLUE[camera]


@contextmanager
def fake_rlbench_modules(flavor: str = "amsolver") -> Iterator[tuple[type, type]]:
    """(Demo, Observation) classes registered as `{flavor}.demo.Demo` and `{flavor}.backend.observation.Observation`."""
    names = [flavor, f"{flavor}.demo", f"{flavor}.backend", f"{flavor}.backend.observation"]
    added = [n for n in names if n not in sys.modules]
    assert len(added) == len(names), f"a real {flavor} is importable here; refusing to shadow it"

    class Observation:
        def __init__(self, **fields):
            self.__dict__.update(fields)

    class Demo:
        def __init__(self, observations, random_seed=None):
            self._observations = observations
            self.random_seed = random_seed

    modules = {n: types.ModuleType(n) for n in names}
    Demo.__module__, Demo.__qualname__ = f"{flavor}.demo", "Demo"
    Observation.__module__, Observation.__qualname__ = f"{flavor}.backend.observation", "Observation"
    modules[f"{flavor}.demo"].Demo = Demo
    modules[f"{flavor}.backend.observation"].Observation = Observation
    sys.modules.update(modules)
    try:
        yield Demo, Observation
    finally:
        for n in added:
            sys.modules.pop(n, None)


@contextmanager
def fake_config_modules(flavor: str = "amsolver") -> Iterator[type]:
    """`{flavor}.observation_config`, `{flavor}.noise_model` and `pyrep.const.RenderMode` while pickling.

    Yields a factory of the ObservationConfig that VLMbench's VLM_dataset stores on a Demo it rewrites.
    """
    import enum

    names = [f"{flavor}.observation_config", f"{flavor}.noise_model", "pyrep", "pyrep.const"]
    assert not any(n in sys.modules for n in names)

    class RenderMode(enum.Enum):
        OPENGL = 1
        OPENGL3 = 2

    class Identity:
        pass

    class CameraConfig:
        def __init__(self):
            self.rgb, self.rgb_noise, self.render_mode = True, Identity(), RenderMode.OPENGL3
            self.image_size = (360, 360)

    class ObservationConfig:
        def __init__(self):
            self.front_camera, self.wrist_camera = CameraConfig(), CameraConfig()
            self.joint_positions_noise, self.gripper_open = Identity(), True

    placed = {f"{flavor}.observation_config": [ObservationConfig, CameraConfig],
              f"{flavor}.noise_model": [Identity], "pyrep.const": [RenderMode]}
    modules = {n: types.ModuleType(n) for n in names}
    for mod, classes in placed.items():
        for cls in classes:
            cls.__module__ = mod
            cls.__qualname__ = cls.__name__
            setattr(modules[mod], cls.__name__, cls)
    sys.modules.update(modules)
    try:
        yield ObservationConfig
    finally:
        for n in names:
            sys.modules.pop(n, None)


def demo_bytes(*, num_obs: int, instructions, seed: int = 0, flavor: str = "amsolver", protocol: int = 5,
               extra_misc=None, with_config: bool = False) -> bytes:
    """A pickled Demo as VLMbench's generator writes it (images set to None, low-dim arrays kept).

    with_config: as VLMbench's data loader rewrites it (an `observation_config` attribute added).
    """
    if with_config:
        with fake_config_modules(flavor) as config_cls:
            return _demo_bytes(num_obs, instructions, seed, flavor, protocol, extra_misc, config_cls())
    return _demo_bytes(num_obs, instructions, seed, flavor, protocol, extra_misc, None)


def _demo_bytes(num_obs, instructions, seed, flavor, protocol, extra_misc, config) -> bytes:
    rng = np.random.default_rng(seed)
    with fake_rlbench_modules(flavor) as (Demo, Observation):
        observations = []
        for i in range(num_obs):
            misc = {"front_camera_extrinsics": rng.normal(size=(4, 4)), "step": i}
            if extra_misc is not None:
                misc["extra"] = extra_misc
            observations.append(Observation(
                front_rgb=None, wrist_rgb=None, front_depth=None, front_point_cloud=None,
                joint_positions=rng.normal(size=7).astype(np.float64), joint_velocities=np.zeros(7),
                gripper_open=float(i % 2), gripper_pose=rng.normal(size=7).astype(np.float32),
                gripper_matrix=np.eye(4), task_low_dim_state=rng.normal(size=3), misc=misc,
                object_informations={"cube": {"pose": rng.normal(size=7)}},
                current_waypoint_name=f"waypoint{i // 3}",
            ))
        demo = Demo(observations, random_seed=np.random.RandomState(seed).get_state())
        if instructions is not None:
            demo.high_level_instructions = instructions
        if config is not None:
            demo.observation_config = config
        return pickle.dumps(demo, protocol=protocol)


class Evil:
    """Unpickling this runs `touch MARKER` with an unrestricted unpickler."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def write_png(path: Path, rgb: tuple[int, int, int], size: int = NATIVE_SIZE) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size, size, 3), rgb, dtype=np.uint8)).save(path)


@dataclass
class EpisodeSpec:
    code: int  # unique per episode: frame colours encode it
    num_frames: int = 10
    instructions: list[str] | None = None  # None: derived from the code
    cameras: tuple[str, ...] = ("front", "wrist")
    flavor: str = "amsolver"
    seed: int | None = None  # Demo.random_seed; default: the code


@dataclass
class VariationSpec:
    layout_split: str
    task: str
    variation: int
    successes: list[EpisodeSpec] = field(default_factory=list)
    failures: list[EpisodeSpec] = field(default_factory=list)


def instruction_for(code: int) -> str:
    return f"Pick up the object number {code} and place it into the red container."


def write_episode(path: Path, spec: EpisodeSpec) -> None:
    for cam in spec.cameras:
        for step in range(spec.num_frames):
            write_png(path / f"{cam}_rgb" / f"{step}.png", colour(spec.code, step, cam))
    texts = spec.instructions if spec.instructions is not None else [instruction_for(spec.code),
                                                                      f"Grasp object {spec.code}."]
    seed = spec.code if spec.seed is None else spec.seed
    (path / "low_dim_obs.pkl").write_bytes(demo_bytes(num_obs=spec.num_frames, instructions=texts, seed=seed,
                                                      flavor=spec.flavor))


def build_layout(root: Path, variations: list[VariationSpec]) -> Path:
    for v in variations:
        var_dir = root / v.layout_split / v.task / f"variation{v.variation}"
        for k, ep in enumerate(v.successes):
            write_episode(var_dir / "episodes" / f"episode{k}", ep)
        for k, ep in enumerate(v.failures):
            write_episode(var_dir / "fail_cases" / f"episode{k}", ep)
    return root


def default_layout() -> list[VariationSpec]:
    """3 splits, 3 tasks, 5 variations, 11 episodes (7 successes, 4 failures); codes 1..11."""
    return [
        VariationSpec("train", "pick_cube_color", 0, successes=[EpisodeSpec(1, num_frames=12), EpisodeSpec(2)],
                      failures=[EpisodeSpec(3, num_frames=8)]),
        VariationSpec("train", "pick_cube_shape", 1, successes=[EpisodeSpec(4, flavor="rlbench")]),
        VariationSpec("valid", "pick_cube_color", 0, successes=[EpisodeSpec(5)], failures=[EpisodeSpec(6)]),
        VariationSpec("test", "pick_cube_size", 0, successes=[EpisodeSpec(7, seed=70)],
                      failures=[EpisodeSpec(8, seed=70), EpisodeSpec(9, seed=70)]),
        VariationSpec("test", "pick_cube_size", 1, successes=[EpisodeSpec(10), EpisodeSpec(11)]),
    ]
