"""Small RLDS datasets written with tensorflow_datasets, shaped like real Open X-Embodiment datasets.

Each dataset mirrors the feature structure of its real counterpart (features.json of the public release):
the instruction where the real one keeps it, the primary camera under its real key plus a second camera,
and a few state/action features. Pixel colours encode (episode, step) so tests can check which camera,
which steps and in which order were stored:

    primary camera:  R = 40 + 20 * episode, G = 8 * step, B = dataset colour      (solid colour: JPEG-safe)
    other camera:    pure red (255, 0, 0)

Actions and states encode (episode, step) too (`action_row`, `state_row`). `bridge_dataset` is not in the
catalog: Octo's copy of BridgeData V2 as it comes (version 1.0.0, cameras image_0..image_3, the instruction
at steps/language_instruction beside a 512-d steps/language_embedding, train and val splits).
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


@dataclass(frozen=True)
class Fixture:
    name: str
    camera: str
    instruction: str  # "obs" (observation/natural_language_instruction), "step", or "chars"
    shape: tuple[int, int]
    blue: int
    splits: dict[str, list[int]]  # split -> episode lengths (steps)
    num_shards: dict[str, int]
    empty_instruction: tuple[int, ...] = ()  # episode numbers (per dataset, over all splits) without instruction
    version: str = "0.1.0"
    cameras: tuple[str, ...] = ()  # other cameras (pure red) instead of the default wrist/hand camera


FIXTURES = [
    Fixture("fractal20220817_data", "image", "obs", (32, 40), 200, {"train": [5, 9, 12, 4, 7, 10]}, {"train": 2},
            empty_instruction=(3,)),
    Fixture("bridge", "image", "obs", (24, 32), 150, {"train": [6, 8, 5], "test": [9, 4]}, {"train": 1, "test": 1}),
    Fixture("taco_play", "rgb_static", "obs", (30, 40), 100, {"train": [7, 11, 6]}, {"train": 1}),
    Fixture("language_table", "rgb", "chars", (18, 32), 60, {"train": [8, 5, 6, 9]}, {"train": 2},
            empty_instruction=(2,)),
    Fixture("austin_buds_dataset_converted_externally_to_rlds", "image", "step", (32, 32), 20,
            {"train": [10, 6, 8]}, {"train": 1}),
    Fixture("bridge_dataset", "image_0", "step", (24, 32), 240, {"train": [6, 9, 5], "val": [7, 4]},
            {"train": 2, "val": 1}, version="1.0.0", cameras=("image_1", "image_2", "image_3")),
]
BY_NAME = {f.name: f for f in FIXTURES}


def caption(fx: Fixture, episode: int) -> str:
    return f"{fx.name.split('_')[0]} task {episode}: put the block in the bowl"


def primary_colour(fx: Fixture, episode: int, step: int) -> tuple[int, int, int]:
    return 40 + 20 * episode, (8 * step) % 256, fx.blue


def action_row(fx: Fixture, episode: int, step: int) -> list[float]:
    """The action of a step as the reader concatenates it (dict actions: leaves in path order)."""
    if fx.instruction == "obs":  # terminate_episode (3), world_vector (3)
        return [0, 0, 1, episode, step, 0.25]
    if fx.instruction == "chars":
        return [episode, step]
    return [episode, step, 0.5, 0, 0, 0, 1]


def state_row(fx: Fixture, episode: int, step: int) -> list[float] | None:
    """The state a reader should find (None: the fixture has no state-like feature)."""
    if fx.name == "language_table":
        return None
    return [step / 4] + [float(episode)] * (14 if fx.name == "taco_play" else 6)


def _features(fx: Fixture):
    import tensorflow_datasets as tfds

    Image, Text, Tensor = tfds.features.Image, tfds.features.Text, tfds.features.Tensor
    h, w = fx.shape
    obs = {fx.camera: Image(shape=(h, w, 3), encoding_format="jpeg" if fx.instruction != "step" else "png")}
    step: dict = {"is_first": np.bool_, "is_last": np.bool_, "is_terminal": np.bool_, "reward": np.float32}
    if fx.name == "taco_play":
        obs["rgb_gripper"] = Image(shape=(16, 16, 3))
        obs["structured_language_instruction"] = Text()
        obs["robot_obs"] = Tensor(shape=(15,), dtype=np.float32)
    elif fx.name == "language_table":
        obs["effector_translation"] = Tensor(shape=(2,), dtype=np.float32)
    else:
        for cam in fx.cameras or ("wrist_image" if fx.instruction == "step" else "hand_image",):
            obs[cam] = Image(shape=(16, 16, 3))
        obs["state"] = Tensor(shape=(7,), dtype=np.float32)
    if fx.instruction == "obs":
        obs["natural_language_instruction"] = Text()
        obs["natural_language_embedding"] = Tensor(shape=(8,), dtype=np.float32)
        step["action"] = tfds.features.FeaturesDict({
            "world_vector": Tensor(shape=(3,), dtype=np.float32),
            "terminate_episode": Tensor(shape=(3,), dtype=np.int32),
        })
    elif fx.instruction == "chars":
        obs["instruction"] = Tensor(shape=(512,), dtype=np.int32)
        step["action"] = Tensor(shape=(2,), dtype=np.float32)
    else:
        step["language_instruction"] = Text()
        step["language_embedding"] = Tensor(shape=(512 if fx.cameras else 8,), dtype=np.float32)
        step["action"] = Tensor(shape=(7,), dtype=np.float32)
        step["discount"] = np.float32
    step["observation"] = tfds.features.FeaturesDict(obs)
    top = {"steps": tfds.features.Dataset(step)}
    if fx.instruction == "step":
        top["episode_metadata"] = tfds.features.FeaturesDict({"file_path": Text()})
    return tfds.features.FeaturesDict(top)


def _episode(fx: Fixture, episode: int, length: int) -> dict:
    text = "" if episode in fx.empty_instruction else caption(fx, episode)
    h, w = fx.shape
    steps = []
    for t in range(length):
        img = np.empty((h, w, 3), np.uint8)
        img[...] = primary_colour(fx, episode, t)
        obs: dict = {fx.camera: img}
        step: dict = {"is_first": t == 0, "is_last": t == length - 1, "is_terminal": t == length - 1,
                      "reward": float(t == length - 1)}
        red = np.zeros((16, 16, 3), np.uint8)
        red[..., 0] = 255
        state = np.asarray(state_row(fx, episode, t) or [], np.float32)
        action = np.asarray(action_row(fx, episode, t), np.float32)
        if fx.name == "taco_play":
            obs.update(rgb_gripper=red, structured_language_instruction="rotate_blue_block_right", robot_obs=state)
        elif fx.name == "language_table":
            obs["effector_translation"] = np.zeros(2, np.float32)
        else:
            for cam in fx.cameras or ("wrist_image" if fx.instruction == "step" else "hand_image",):
                obs[cam] = red
            obs["state"] = state
        if fx.instruction == "obs":
            # real datasets repeat the instruction on every step; some leave the first step(s) empty
            obs["natural_language_instruction"] = text if t > 0 or episode % 2 == 0 else ""
            obs["natural_language_embedding"] = np.zeros(8, np.float32)
            step["action"] = {"world_vector": action[3:], "terminate_episode": action[:3].astype(np.int32)}
        elif fx.instruction == "chars":
            codes = np.zeros(512, np.int32)
            codes[: len(text)] = [ord(c) for c in text]
            obs["instruction"] = codes
            step["action"] = action
        else:
            step.update(language_instruction=text, language_embedding=np.zeros(512 if fx.cameras else 8, np.float32),
                        action=action, discount=1.0)
        step["observation"] = obs
        steps.append(step)
    ep: dict = {"steps": steps}
    if fx.instruction == "step":
        ep["episode_metadata"] = {"file_path": f"/raw/{fx.name}/episode_{episode}.npy"}
    return ep


def episode_numbers(fx: Fixture) -> dict[str, list[int]]:
    """Episode numbers per split (numbered over all splits in split order)."""
    out, n = {}, 0
    for split, lengths in fx.splits.items():
        out[split] = list(range(n, n + len(lengths)))
        n += len(lengths)
    return out


def build(fx: Fixture, data_dir: Path) -> Path:
    """Write one fixture as a TFDS-prepared dataset: data_dir/<name>/<version>/ (version as in the release)."""
    import tensorflow_datasets as tfds

    numbers = episode_numbers(fx)
    split_eps = {split: [(n, _episode(fx, n, length)) for n, length in zip(numbers[split], lengths, strict=True)]
                 for split, lengths in fx.splits.items()}
    builders = []
    for split, eps in split_eps.items():  # one split at a time so each split gets its own shard count
        b = tfds.dataset_builders.store_as_tfds_dataset(
            name=fx.name, version=fx.version, features=_features(fx), split_datasets={split: eps},
            data_dir=str(data_dir / ".staging" / split), disable_shuffling=True,
            download_config=tfds.download.DownloadConfig(num_shards=fx.num_shards[split]))
        builders.append(b)
    return _merge_splits(fx, data_dir, builders)


def _merge_splits(fx: Fixture, data_dir: Path, builders: list) -> Path:
    """Combine per-split prepared dirs into one version dir with one dataset_info listing every split."""
    import shutil

    import tensorflow_datasets as tfds

    target = data_dir / fx.name / fx.version
    target.mkdir(parents=True)
    splits = []
    for b in builders:
        src = Path(b.data_dir)
        for f in src.iterdir():
            if ".tfrecord" in f.name:
                shutil.copy(f, target / f.name)
        splits.extend(b.info.splits.values())
    first = Path(builders[0].data_dir)
    shutil.copy(first / "features.json", target / "features.json")
    info = tfds.builder_from_directory(str(first)).info
    info.set_splits(tfds.core.SplitDict(splits))
    info.write_to_directory(str(target))
    shutil.rmtree(data_dir / ".staging")
    return target


def build_all(data_dir: Path) -> Path:
    for fx in FIXTURES:
        build(fx, data_dir)
    return data_dir


def killing_read_unit(source, unit, writer) -> None:
    """OpenXSource.read_unit that SIGKILLs its own process in the middle of unit KILL_AT (a crash mid-write)."""
    from vlcdata.sources import openx

    if unit.index == int(os.environ["VLC_TEST_KILL_AT"]):
        class Once:
            def __init__(self) -> None:
                self.n = 0

            def add(self, ep) -> None:
                writer.add(ep)
                self.n += 1
                if self.n == 1:
                    os.kill(os.getpid(), signal.SIGKILL)

            def reject(self, item, reason, **tags) -> None:
                writer.reject(item, reason, **tags)

        return openx._ORIGINAL_READ(source, unit, Once())
    return openx._ORIGINAL_READ(source, unit, writer)
