"""Each source's settings, declared once: the options of its `vlcdata generate/ingest` command, their checks,
its fingerprint and its reproduction command are read from these fields (`vlcdata.core.options`).

Field order is the fingerprint's order (what `.vlcdata/run.json` and manifest.json's `config` hold);
`command_order`, where a class has one, is the order of the reproduction command. Fields with
`identity=False` are CLI spellings whose resolved value a `derived` field carries under the fingerprint's
key (`--tasks`/`--split` -> `tasks`, the task list), or choices of how to read that are not the data.
Imports nothing heavy: building the CLI must not load MuJoCo, TensorFlow or PyAV.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from vlcdata.core.errors import UserError
from vlcdata.core.frames import ASPECTS
from vlcdata.core.options import derived, option

MW_EPISODE_LIMIT = 500  # Meta-World's episode limit (steps)
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")  # = sim.CAMERAS


@dataclass(kw_only=True)
class MetaWorldSettings:
    """`vlcdata generate metaworld`. The fields marked `unit` go into every work unit's payload."""

    source: ClassVar[str] = "metaworld"
    command: ClassVar[str] = "vlcdata generate metaworld"
    command_order: ClassVar[tuple[str, ...]] = (
        "tasks", "successes", "failures", "noise", "failure_steps", "expert_max_steps", "success_tail", "max_draws",
        "seed", "frames", "resolution", "camera", "full_quality", "split_name", "val_fraction", "episodes_per_unit",
        "format", "out")

    tasks: str | None = option(None, "'all' or comma-separated V3 task names (e.g. reach-v3,push-v3).",
                               identity=False)
    split: str | None = option(None, "A task split from manifests/metaworld.json: mw50, mw40 or mw10.",
                               identity=False, command=False)
    task_names: list[str] | None = derived("tasks")
    successes: int = option(40, "Successful expert episodes per task.", min=0)
    failures: int = option(32, "Failed noisy-expert episodes per task.", min=0)
    seed: int = option(0, "Base seed: every episode's seeds derive from it.", min=0)
    noise: float = option(0.7, "Probability that a failure run's action is uniform random.", min=0.0, max=1.0)
    failure_steps: int = option(200, "Length of a failure run (steps).", min=1, max=MW_EPISODE_LIMIT)
    expert_max_steps: int = option(500, "Give up an expert run after this.", min=1, max=MW_EPISODE_LIMIT)
    success_tail: int = option(5, "Steps kept after the success flag first rises.", min=0)
    max_draws: int = option(50, "Seeds drawn per episode before giving it up (reported as rejected).", min=1)
    frames: int = option(48, "Stored frames per episode (K).", min=1)
    resolution: int = option(224, "Frame height and width in pixels.", min=16, max=2048)
    camera: str = option("corner", "Fixed camera: corner, corner2, corner3, corner4, topview.", choices=CAMERAS)
    full_quality: bool = option(False, "Render as shipped (multisampling, shadows, reflections; ~7x slower).")
    val_fraction: float = option(0.1, "Fraction of each task's episodes put in split 'val' (rest 'train').",
                                 min=0.0, below=1.0)
    split_name: str | None = option(None, "Put every episode in this split (e.g. test).")
    split_rule: str | None = derived()
    episodes_per_unit: int = option(4, "Episodes per work unit (resume grain).", min=1)

    UNIT_FIELDS: ClassVar[tuple[str, ...]] = ("seed", "noise", "failure_steps", "expert_max_steps", "success_tail",
                                              "max_draws", "frames", "resolution", "camera", "full_quality")

    def checks(self) -> None:
        if self.successes + self.failures == 0:
            raise UserError("nothing to generate: --successes and --failures are both 0")
        if self.split_name is not None and not (self.split_name.isidentifier() and self.split_name.islower()):
            raise UserError("--split-name must be a lower-case word such as train, val or test")

    def unit_config(self) -> dict[str, Any]:
        """What every unit's payload carries (so a unit is fully described by its payload)."""
        return {name: getattr(self, name) for name in self.UNIT_FIELDS}


@dataclass(kw_only=True)
class LeRobotSettings:
    """`vlcdata ingest lerobot`."""

    source: ClassVar[str] = "lerobot"
    command: ClassVar[str] = "vlcdata ingest lerobot"

    root: Path | None = option(None, "Local LeRobot dataset (the directory holding meta/info.json).",
                               identity=False)
    repo_id: str | None = option(None, "Hugging Face Hub dataset id, e.g. lerobot/taco_play (downloaded when "
                                 "online; a cached copy is used offline).", identity=False)
    origin: str | None = derived()  # the repo id, or the resolved --root
    revision: str | None = option(None, "Hub revision (branch, tag such as v3.0, or commit).")
    cache_dir: Path | None = option(None, "Where Hub downloads go (default: the HF cache).", identity=False,
                                    command=False)
    camera: str | None = option(None, "Video/image feature key, e.g. observation.images.top (default: the first "
                                "declared camera whose files exist, videos first).")
    frames: int = option(48, "Stored frames per episode (K), uniform over it.", min=1)
    resolution: int = option(224, "Stored frames are RESOLUTION x RESOLUTION.", min=8)
    aspect: str = option("crop", "Non-square frames: crop (centre square) or pad (borders).", choices=ASPECTS)
    val_fraction: float = option(0.0, "Re-split: move this fraction of the source's train episodes (by key hash) "
                                 "to val. Default 0: info.json's splits are kept.", min=0.0, max=1.0)
    split_rule: str | None = derived()
    limit: int | None = option(None, "Only the first N episodes (try a large dataset).", min=1)
    episodes_per_unit: int = option(50, "Episodes per work unit (resume grain; each unit writes its own "
                                    "shard/video).", min=1)

    def checks(self) -> None:
        if (self.root is None) == (self.repo_id is None):
            raise UserError("give exactly one of --root (a local dataset) or --repo-id (a Hub dataset)")


@dataclass(kw_only=True)
class OpenXSettings:
    """`vlcdata ingest openx`."""

    source: ClassVar[str] = "openx"
    command: ClassVar[str] = "vlcdata ingest openx"
    command_order: ClassVar[tuple[str, ...]] = (
        "data_dir", "datasets", "out", "frames", "resolution", "aspect", "val_fraction", "format", "camera",
        "instruction_key")

    data_dir: str = option(help="Directory holding <dataset>/<version>/ TFDS folders (local or gs://...).")
    datasets: str = option("language", "`language` (the data dir's language-annotated datasets: the catalog's "
                           "language subset and every uncatalogued builder with an instruction feature) or "
                           "comma-separated dataset names (any builder in the data dir).", identity=False)
    dataset_versions: dict[str, str] | None = derived("datasets")
    units: int | None = derived()
    keys: dict[str, Any] | None = derived()
    camera: str | None = option(None, "Camera key under steps/observation/ for every chosen dataset (default: the "
                                "catalog's, else the first third-person 3-channel image in features.json).",
                                identity=False)
    instruction_key: str | None = option(None, "Instruction feature (e.g. steps/language_instruction, or a name "
                                         "under steps/ or steps/observation/) for every chosen dataset.",
                                         identity=False)
    list_only: bool = option(False, "Print every builder in --data-dir (catalogued or not): version, files, "
                             "episodes per split, the camera and instruction it would be read with (or why it "
                             "cannot be), and what --datasets would read; convert nothing.", flag="--list",
                             identity=False, command=False)
    catalog: Path | None = option(None, "Dataset catalog (default: manifests/openx.yaml).", identity=False,
                                  command=False)
    frames: int = option(48, "Frames stored per episode (uniform over the video).", min=1)
    resolution: int = option(224, "Stored frames are RESOLUTION x RESOLUTION.", min=8)
    aspect: str = option("crop", "Non-square cameras: crop (centre crop of the short side, default) or pad "
                         "(whole frame, black borders).", choices=ASPECTS)
    val_fraction: float = option(0.0, "Re-split: move this fraction of the train episodes (chosen by key hash) "
                                 "to val. Default 0: every episode keeps its RLDS split.", min=0.0, max=1.0)
    split_rule: str | None = derived()


@dataclass(kw_only=True)
class VLMbenchSettings:
    """`vlcdata ingest vlmbench`."""

    source: ClassVar[str] = "vlmbench"
    command: ClassVar[str] = "vlcdata ingest vlmbench"
    command_order: ClassVar[tuple[str, ...]] = ("root", "out", "camera", "frames", "resolution", "format", "splits")

    root: Path = option(help="VLMbench dataset root (holds train/, valid*/, test*/).")
    splits: str | None = option(None, "Comma-separated splits: train, val, test, or folder names such as "
                                "valid_unseen (default: every split folder present).", identity=False)
    split_names: list[str] | None = derived("splits")  # the layout splits the plan found
    units: int | None = derived()
    camera: str = option("front", "Camera to store: front, wrist, left_shoulder, right_shoulder, overhead.")
    frames: int = option(48, "Frames stored per episode (uniform over the video).", min=1)
    resolution: int = option(224, "Stored frame size: shorter side resized to this, centre-cropped square.", min=8)

    def split_list(self) -> list[str] | None:
        if self.splits is None:
            return None
        names = [s.strip() for s in self.splits.split(",") if s.strip()]
        if not names:
            raise UserError("--splits is empty; give e.g. --splits train,val")
        return names
