"""VLMbench (RLBench-style) episode folders -> Episodes; one work unit per variation directory.

Layout, as written by VLMbench's `tools/dataset_generator_NLP.py` (and RLBench's generator):

    {root}/{split}/{task}/variation{N}/episodes/episode{K}/{camera}_rgb/{i}.png + low_dim_obs.pkl
    {root}/{split}/{task}/variation{N}/fail_cases/episode{K}/...                 (failed trajectories)

`split` is `train`, `valid`, `test`, or the released dataset's `valid_seen`, `valid_unseen`, `test_seen`,
`test_unseen`; all `valid*` map to our `val`, all `test*` to `test`. The caption of a success is the first
entry of its Demo's `high_level_instructions` (VLMbench stores a list of phrasings; a plain string is
accepted too). Fail cases are negatives: caption None, success False; their instruction is kept in
`extra["instruction"]`.

Groups: VLMbench numbers fail cases with their own counter (`fail_cases/episode{fail_idx}`), so the
layout names no success/failure pairing; what episodes of one variation share is the variation's scene
set-up. Every episode therefore gets `group = vlmbench_{task}_{split dir}_variation{N}`, and the paper's
test groups (one scene initialization, one success, alternative failed grasps) are variation folders.
`extra["init_seed"]` adds a hash of the Demo's stored `random_seed` (numpy RNG state taken just before
the scene reset) so evaluators can refine groups to exactly-shared initializations where the data has them.

Frames: PNGs are ordered by their integer name (`10.png` after `9.png`), must be numbered 0..n-1 and
match the Demo's observation count; only the K stored frames are decoded. Each frame is resized so its
shorter side is `resolution` and centre-cropped to a square (VLMbench renders square 360x360 images, for
which this is a plain resize).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from vlcdata.core import limits
from vlcdata.core.episode import Episode, make_key
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.frames import to_square
from vlcdata.core.fsutil import check_inside
from vlcdata.core.sampling import storage_indices
from vlcdata.pipeline.units import UnitWriter, WorkUnit
from vlcdata.sources.vlmbench.safe_pickle import Demo, load_demo

SOURCE = "vlmbench"
CAMERAS = ("front", "wrist", "left_shoulder", "right_shoulder", "overhead")
SPLITS = ("train", "val", "test")
LOW_DIM_PICKLE = "low_dim_obs.pkl"
FPS = 20.0  # RLBench/PyRep simulate at dt = 0.05 s and record one observation per step
EMBODIMENT = "franka-panda"
CITATION = {
    "citation": "Zheng, Chen, Jenkins, Wang. VLMbench: A Compositional Benchmark for Vision-and-Language "
    "Manipulation. NeurIPS 2022 Datasets and Benchmarks Track.",
    "bibtex_key": "zheng2022vlmbench",
    "url": "https://github.com/eric-ai-lab/VLMbench",
    "license": "CC BY 4.0 (dataset), MIT (code)",
}

_LAYOUT_SPLIT = re.compile(r"^(train|valid|val|test)(?:_(seen|unseen))?$")
_VARIATION = re.compile(r"^variation(\d+)$")
_EPISODE = re.compile(r"^episode(\d+)$")
_FRAME = re.compile(r"^(\d+)\.png$")


def layout_split(dirname: str) -> str | None:
    """Our split name for a layout split directory (`valid_unseen` -> `val`), None if it is not one."""
    m = _LAYOUT_SPLIT.match(dirname)
    if not m:
        return None
    return {"train": "train", "valid": "val", "val": "val", "test": "test"}[m.group(1)]


def _numbered(parent: Path, pattern: re.Pattern[str]) -> list[tuple[int, Path]]:
    if not parent.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in parent.iterdir() if p.is_dir() and (m := pattern.match(p.name))]
    return sorted(found)


def _select_split_dirs(root: Path, splits: list[str] | None) -> list[Path]:
    present = sorted((p for p in root.iterdir() if p.is_dir() and layout_split(p.name)),
                     key=lambda p: (SPLITS.index(layout_split(p.name) or "train"), p.name))
    if not present:
        raise UserError(f"--root {root} has no VLMbench layout: expected train/, valid*/ or test*/ folders "
                        "holding {task}/variation{N}/episodes/")
    if not splits:
        return present
    chosen: list[Path] = []
    for name in splits:
        if name not in SPLITS and not _LAYOUT_SPLIT.match(name):
            raise UserError(f"unknown split {name!r}; choose from {', '.join(SPLITS)} "
                            "(or a folder name such as valid_seen, test_unseen)")
        match = [p for p in present if p.name == name or (name in SPLITS and layout_split(p.name) == name)]
        if not match:
            raise UserError(f"--root {root} has no folder for split {name!r} "
                            f"(found: {', '.join(p.name for p in present)})")
        chosen.extend(p for p in match if p not in chosen)
    return chosen


def episode_dirs(variation_dir: Path) -> list[tuple[str, int, Path]]:
    """(kind, K, path) of a variation's episodes: successes first, then fail cases, each by number."""
    out = [("episode", k, p) for k, p in _numbered(variation_dir / "episodes", _EPISODE)]
    out += [("fail", k, p) for k, p in _numbered(variation_dir / "fail_cases", _EPISODE)]
    return out


def discover_units(root: Path, splits: list[str] | None, *, camera: str, frames: int,
                   resolution: int) -> list[WorkUnit]:
    """One WorkUnit per variation directory, in a stable order; UserError when the layout is wrong."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"--root {root} is not a directory")
    if camera not in CAMERAS:
        raise UserError(f"unknown --camera {camera!r}; choose from {', '.join(CAMERAS)}")
    units: list[WorkUnit] = []
    with_camera = 0
    cameras_seen: set[str] = set()
    for split_dir in _select_split_dirs(root, splits):
        split = layout_split(split_dir.name)
        for task_dir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
            for n, var_dir in _numbered(task_dir, _VARIATION):
                episodes = episode_dirs(var_dir)
                if not episodes:
                    continue
                for _, _, ep_dir in episodes:
                    if (ep_dir / f"{camera}_rgb").is_dir():
                        with_camera += 1
                    elif not cameras_seen:
                        cameras_seen.update(c for c in CAMERAS if (ep_dir / f"{c}_rgb").is_dir())
                units.append(WorkUnit(
                    index=len(units),
                    uid=f"{split_dir.name}/{task_dir.name}/{var_dir.name}",
                    payload={"root": str(root), "dir": str(var_dir.relative_to(root)), "split": split,
                             "layout_split": split_dir.name, "task": task_dir.name, "variation": n,
                             "camera": camera, "frames": frames, "resolution": resolution},
                ))
    if not units:
        raise UserError(f"--root {root} holds no {{task}}/variation{{N}}/episodes/episode{{K}} folders "
                        "in the selected splits")
    if with_camera == 0:
        other = f" (episodes have: {', '.join(sorted(cameras_seen))})" if cameras_seen else ""
        raise UserError(f"no episode has a {camera}_rgb folder{other}; choose another --camera")
    return units


def read_png(path: Path, size: int) -> np.ndarray:
    try:
        with Image.open(path) as im:
            limits.check_image(*im.size, f"{path.parent.name}/{path.name}: PNG")
            im.load()
            return to_square(im, size, "crop")
    except DataError:
        raise
    except Exception as exc:  # PIL raises many types for bad files (OSError, SyntaxError, DecompressionBomb...)
        raise DataError(f"{path.parent.name}/{path.name}: undecodable PNG ({exc})") from None


def frame_files(camera_dir: Path) -> list[Path]:
    """The camera's PNGs in step order; DataError unless they are exactly 0.png .. (n-1).png."""
    if not camera_dir.is_dir():
        raise DataError(f"missing camera folder {camera_dir.name}/")
    numbered = sorted((int(m.group(1)), p) for p in camera_dir.iterdir() if (m := _FRAME.match(p.name)))
    if not numbered:
        raise DataError(f"{camera_dir.name}/ holds no frames")
    for expected, (i, _) in enumerate(numbered):
        if i != expected:
            raise DataError(f"{camera_dir.name}/ is missing frame {expected}.png")
    return [p for _, p in numbered]


def instructions(demo: Demo) -> list[str]:
    raw = demo.__dict__.get("high_level_instructions")
    if isinstance(raw, str):
        raw = [raw]
    if not isinstance(raw, (list, tuple)):
        return []
    return [s.strip() for s in raw if isinstance(s, str) and s.strip()]


def init_seed_hash(demo: Demo) -> str | None:
    """A short hash of the numpy RNG state the scene was initialised from, if the Demo kept it."""
    seed = demo.__dict__.get("random_seed")
    if not isinstance(seed, tuple) or len(seed) < 2 or not isinstance(seed[1], np.ndarray):
        return None
    rest = tuple(seed[2:8])  # numpy's RNG state: (name, keys, pos, has_gauss, cached_gaussian): plain numbers
    if not all(isinstance(v, (int, float)) and abs(v) < 2**64 for v in rest):
        return None  # anything else is not an RNG state; never repr() what a pickle built
    h = hashlib.sha1(np.ascontiguousarray(seed[1]).tobytes())
    h.update(repr(rest).encode())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lives and what it is (read from the unit payload)."""

    path: Path
    kind: str  # "episode" (success) or "fail"
    number: int
    split: str
    layout_split: str
    task: str
    variation: int

    @property
    def episode_id(self) -> str:
        prefix = self.layout_split.partition("_")[2]  # "seen"/"unseen" in the released dataset, else ""
        core = f"variation{self.variation}-{self.kind}{self.number}"
        return f"{prefix}-{core}" if prefix else core

    @property
    def group(self) -> str:
        return make_key(SOURCE, self.task, self.layout_split, f"variation{self.variation}")


def read_episode(ref: EpisodeRef, *, camera: str, frames: int, resolution: int, root: Path | None = None) -> Episode:
    """One VLMbench episode as an Episode (DataError on anything wrong with it, and on any file that a
    symlink leads outside `root`)."""
    pkl = ref.path / LOW_DIM_PICKLE
    if not pkl.is_file():
        raise DataError(f"missing {LOW_DIM_PICKLE}")
    if root is not None:
        check_inside(root, pkl)
    demo = load_demo(pkl)
    files = frame_files(ref.path / f"{camera}_rgb")
    if root is not None:
        for f in files:
            check_inside(root, f)
    num_steps = len(files)
    if len(demo) and len(demo) != num_steps:
        raise DataError(f"{camera}_rgb/ has {num_steps} frames but {LOW_DIM_PICKLE} has {len(demo)} observations")
    texts = instructions(demo)
    success = ref.kind == "episode"
    if success and not texts:
        raise DataError(f"{LOW_DIM_PICKLE} has no high_level_instructions")
    steps = storage_indices(num_steps, frames)
    decoded: dict[int, np.ndarray] = {}
    for s in steps:
        if int(s) not in decoded:
            decoded[int(s)] = read_png(files[int(s)], resolution)
    extra: dict[str, Any] = {"variation": ref.variation, "episode": ref.number, "fail_case": not success,
                             "layout_split": ref.layout_split}
    if texts:
        extra["instruction"] = texts[0]
        if len(texts) > 1:
            extra["instructions"] = texts
    seed = init_seed_hash(demo)
    if seed:
        extra["init_seed"] = seed
    return Episode(
        key=make_key(SOURCE, ref.task, ref.split, ref.episode_id), source=SOURCE, dataset=SOURCE,
        split=ref.split, caption=texts[0] if success else None, success=success, task=ref.task,
        frames=np.stack([decoded[int(s)] for s in steps]), frame_steps=[int(s) for s in steps],
        num_steps=num_steps, fps=FPS, embodiment=EMBODIMENT, camera=camera, group=ref.group, extra=extra,
    )


@dataclass(frozen=True)
class VLMbenchSource:
    """One work unit per variation folder of the chosen splits under `root` (see the module docstring)."""

    root: Path
    splits: tuple[str, ...] | None
    camera: str
    frames: int
    resolution: int
    name: str = SOURCE

    def plan(self) -> list[WorkUnit]:
        return discover_units(self.root, list(self.splits) if self.splits else None, camera=self.camera,
                              frames=self.frames, resolution=self.resolution)

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        """Every episode and fail case of one variation folder; bad ones are rejected."""
        p = unit.payload
        root = Path(p["root"])
        for kind, number, path in episode_dirs(root / p["dir"]):
            ref = EpisodeRef(path=path, kind=kind, number=number, split=p["split"], layout_split=p["layout_split"],
                             task=p["task"], variation=p["variation"])
            try:
                episode = read_episode(ref, camera=p["camera"], frames=p["frames"], resolution=p["resolution"],
                                       root=root)
            except DataError as exc:
                writer.reject(str(path.relative_to(root)), str(exc))
                continue
            except Exception as exc:  # anything else from third-party decoding costs this episode, not the unit
                writer.reject(str(path.relative_to(root)), f"unreadable episode ({type(exc).__name__}: "
                              f"{str(exc)[:200]})")
                continue
            writer.add(episode)
