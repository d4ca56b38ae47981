"""Open X-Embodiment (RLDS, TFDS-prepared) -> Episodes: one work unit per input TFRecord file.

Layout read: `DATA_DIR/<dataset>/<version>/` with `dataset_info.json`, `features.json` and TFRecord
shards, opened with `tfds.builder_from_directory` (local paths and `gs://` alike). Which camera, where the
instruction lives and how it is encoded come from the catalog, else from features.json (`catalog`,
`features`); each episode keeps its RLDS split unless `val_fraction` re-splits train by key hash. TFDS
and TensorFlow access is in `builders`, one episode's conversion in `episodes`, `--list` in `listing`.
Records are read in file order, so episode order and keys are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vlcdata.core import lfs
from vlcdata.core.errors import DataError, UserError
from vlcdata.pipeline.units import UnitWriter, WorkUnit
from vlcdata.sources.openx.builders import FoundDataset, import_tf, open_builder
from vlcdata.sources.openx.catalog import DatasetSpec
from vlcdata.sources.openx.episodes import SOURCE, episode_from_features, parse_spec, step_vectors
from vlcdata.sources.openx.records import good_records


@dataclass(frozen=True)
class FilePlan:
    dataset: str
    version: str
    split: str
    path: str
    episodes: int


def _inside(path: str, root: str) -> bool:
    """Whether a file named by dataset_info.json lies inside the builder directory (local paths and URLs)."""
    if "://" in root or "://" in path:
        parts = path.split("/")
        return path.startswith(root.rstrip("/") + "/") and ".." not in parts and "." not in parts[1:]
    return Path(path).resolve().is_relative_to(Path(root).resolve())


def missing_files(found: FoundDataset) -> tuple[list[str], int]:
    """(names of the TFRecord files dataset_info.json lists that are not on disk, how many it lists). Only
    local builders are checked (a `gs://` listing would cost a request per file)."""
    builder = open_builder(found.builder_dir)
    paths = [str(p) for split in builder.info.splits.keys() for p in builder.info.splits[split].filepaths]
    if "://" in found.builder_dir:
        return [], len(paths)
    return [p.rsplit("/", 1)[-1] for p in paths if not Path(p).is_file()], len(paths)


def missing_text(name: str, found: FoundDataset, missing: list[str], total: int) -> str:
    shown = ", ".join(missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
    return (f"{name}: {len(missing)} of {total} TFRecord file(s) listed in dataset_info.json are missing ({shown}); "
            f"download them into {found.builder_dir}, or leave {name} out of --datasets")


def plan_files(spec: DatasetSpec, found: FoundDataset) -> list[FilePlan]:
    """One entry per TFRecord file of every split, in split then shard order (from dataset_info.json).

    dataset_info.json is data: its `filepathTemplate` (and split names) must not name files outside the
    builder directory, or the run would read whatever they point at."""
    builder = open_builder(found.builder_dir)
    plans = []
    for split in sorted(builder.info.splits.keys()):
        info = builder.info.splits[split]
        lengths = list(info.shard_lengths) or [None] * len(info.filepaths)
        for path, n in zip(info.filepaths, lengths, strict=True):
            if not _inside(str(path), found.builder_dir):
                raise UserError(f"{spec.name}: dataset_info.json names file {path}, outside its builder directory "
                                f"{found.builder_dir}")
            plans.append(FilePlan(spec.name, found.version, split, str(path), int(n or 0)))
    missing, total = missing_files(found)
    if missing:  # refuse before any work (reading would call each one a corrupt record, after the others)
        raise UserError(missing_text(spec.name, found, missing, total))
    pointers = [p.path for p in plans if "://" not in p.path and lfs.is_pointer(Path(p.path))]
    if pointers:  # cloned without git-lfs: TFRecord reads would fail as corrupt records
        raise UserError(f"{spec.name}: {len(pointers)} of {total} TFRecord file(s) are Git LFS pointers, not the "
                        f"files (first: {pointers[0].rsplit('/', 1)[-1]}): run `git lfs pull` in {found.builder_dir}")
    return plans


def _record_dataset(tf, path: str):
    """A plain TFRecord reader: no autotuning. tf.data's autotune thread sleeps with a growing backoff, and
    destroying the iterator waits for it to wake: measured, up to 2 s of idle wall time per file."""
    options = tf.data.Options()
    options.autotune.enabled = False
    return tf.data.TFRecordDataset(path).with_options(options)


@dataclass(frozen=True)
class Options:
    """Per-run conversion options that every unit needs (and that define the output)."""

    frames: int = 48
    resolution: int = 224
    aspect: str = "crop"
    val_fraction: float = 0.0  # > 0: move this fraction of train episodes (by key hash) to val


def unit_payload(p: FilePlan, s: DatasetSpec, opts: Options) -> dict:
    """Everything a unit needs to read one file (and what a rerun compares to trust its record)."""
    return {
        "dataset": p.dataset, "version": p.version, "split": p.split, "file": p.path, "episodes": p.episodes,
        "image_key": s.image_key, "instruction_path": s.instruction_path,
        "instruction_encoding": s.instruction_encoding, "channel_order": s.channel_order,
        "embodiment": s.embodiment, "fps": s.fps, "frames": opts.frames, "resolution": opts.resolution,
        "aspect": opts.aspect, "val_fraction": opts.val_fraction, "action_paths": list(s.action_paths),
        "state_path": s.state_path,
    }


@dataclass(frozen=True)
class OpenXSource:
    """Every TFRecord file of the chosen (catalog entry, dataset found in the data dir) pairs, in order."""

    datasets: tuple[tuple[DatasetSpec, FoundDataset], ...]
    options: Options
    name: str = SOURCE

    def plan(self) -> list[WorkUnit]:
        units = []
        for spec, found in self.datasets:
            for p in plan_files(spec, found):
                units.append(WorkUnit(index=len(units), uid=f"{p.dataset}/{p.version}/{p.path.rsplit('/', 1)[-1]}",
                                      payload=unit_payload(p, spec, self.options)))
        return units

    def read_unit(self, unit: WorkUnit, writer: UnitWriter) -> None:
        """Every episode of one TFRecord file (bad ones rejected, tagged with their dataset)."""
        tf, _ = import_tf()
        p = unit.payload
        builder = open_builder(p["file"].rsplit("/", 1)[0])
        spec = parse_spec(builder, p)
        image_path = f"steps/observation/{p['image_key']}"
        stem = p["file"].rsplit("/", 1)[-1]
        framing = good_records(p["file"])  # TensorFlow trusts length headers: check them first
        records = iter(_record_dataset(tf, p["file"]).take(framing.records))
        i = 0
        while True:
            try:
                raw = next(records)
            except StopIteration:
                if framing.problem:
                    writer.reject(f"{p['dataset']}/{stem}#{i}+",
                                  f"corrupt record ({framing.problem}); rest of file skipped", dataset=p["dataset"])
                break
            except tf.errors.OpError as exc:  # truncated or corrupt record: the rest of the file is unreadable
                writer.reject(f"{p['dataset']}/{stem}#{i}+",
                              f"corrupt record ({type(exc).__name__}); rest of file skipped", dataset=p["dataset"],
                              watch=[] if "://" in p["file"] else [p["file"]])  # re-downloaded: read again
                break
            item = f"{p['dataset']}/{stem}#{i}"
            try:
                ex = {k: v.numpy() for k, v in tf.io.parse_single_example(raw, spec).items()}
                steps = len(ex[image_path])
                ep = episode_from_features(ex[image_path], ex[p["instruction_path"]], p, i,
                                           action=step_vectors(ex, p["action_paths"], steps),
                                           state=step_vectors(ex, [p["state_path"]] if p["state_path"] else [], steps))
            except tf.errors.OpError as exc:
                writer.reject(item, f"unparseable episode ({type(exc).__name__})", dataset=p["dataset"])
            except DataError as exc:
                writer.reject(item, str(exc), dataset=p["dataset"])
            else:
                writer.add(ep)
            i += 1
