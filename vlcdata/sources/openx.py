"""Open X-Embodiment (RLDS, TFDS-prepared) -> Episodes: one work unit per input TFRecord file.

Layout read: `DATA_DIR/<dataset>/<version>/` with `dataset_info.json`, `features.json` and TFRecord
shards, opened with `tfds.builder_from_directory` (local paths and `gs://` alike). Which camera, where the
instruction lives and how it is encoded come from the catalog `manifests/openx.yaml`.

Why the reader parses records itself: an RLDS episode is one `tf.train.Example` holding every step's
every feature (several cameras, depth, actions). A unit parses only the two features it needs (the
primary camera's *encoded* image bytes and the instruction) using the builder's own `tf_example_spec`,
picks the K stored steps with `vlcdata.sampling.storage_indices`, and decodes only those K images (JPEG
decoding at reduced scale where PIL can). Records are read in file order, so episode order and keys are
deterministic. TensorFlow is imported lazily, only by functions that need it (the `openx` extra).
"""

from __future__ import annotations

import glob as globlib
import hashlib
import importlib.util
import io
import os
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from vlcdata.episode import Episode, make_key
from vlcdata.errors import DataError, UserError
from vlcdata.executor import UnitWriter, WorkUnit
from vlcdata.frames import to_square
from vlcdata.sampling import storage_indices

SOURCE = "openx"
CATALOG_PATH = Path(__file__).resolve().parents[2] / "manifests" / "openx.yaml"
LANGUAGE = "language"  # --datasets value meaning "every dataset of the catalog's language subset"
ASPECTS = ("crop", "pad")
ENCODINGS = ("string", "char_codes")
EXTRA_HINT = "Open X ingest needs TensorFlow and tensorflow-datasets: pip install '.[openx]'"


# ----------------------------------------------------------------------------------------------- catalog


@dataclass(frozen=True)
class DatasetSpec:
    """What the reader needs to know about one Open X dataset (one catalog entry)."""

    name: str
    version: str
    image_key: str  # under steps/observation/
    instruction_path: str  # flattened feature path, e.g. steps/language_instruction
    instruction_encoding: str  # string | char_codes
    channel_order: str  # rgb | bgr (as stored)
    embodiment: str
    fps: float
    language_subset: bool
    citation: str
    url: str
    license: str

    @property
    def image_path(self) -> str:
        return f"steps/observation/{self.image_key}"

    def source_info(self) -> dict[str, str]:
        return {"citation": self.citation, "url": self.url, "license": self.license,
                "embodiment": self.embodiment, "camera": self.image_key, "instruction": self.instruction_path}


def load_catalog(path: Path | None = None) -> dict[str, DatasetSpec]:
    """Parse manifests/openx.yaml (defaults merged into every entry)."""
    path = Path(path) if path else CATALOG_PATH
    if not path.is_file():
        raise UserError(f"Open X catalog {path} not found")
    doc = yaml.safe_load(path.read_text())
    defaults = doc.get("defaults", {})
    out = {}
    for name, entry in doc["datasets"].items():
        e = {**defaults, **entry}
        instr = e["instruction"]
        spec = DatasetSpec(
            name=name, version=str(e["version"]), image_key=e["image_key"], instruction_path=instr["path"],
            instruction_encoding=instr.get("encoding", "string"), channel_order=e.get("channel_order", "rgb"),
            embodiment=e["embodiment"], fps=float(e["fps"]), language_subset=bool(e["language_subset"]),
            citation=str(e.get("citation", "")).strip(), url=str(e.get("url", "")), license=str(e.get("license", "")),
        )
        if spec.instruction_encoding not in ENCODINGS or spec.channel_order not in ("rgb", "bgr"):
            raise ValueError(f"{path}: {name}: bad instruction encoding or channel order")
        out[name] = spec
    return out


# ------------------------------------------------------------------------------------------- tensorflow


def _quiet_tf_env() -> None:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # only parsing here; also silences a start-up notice


def _tf_installed() -> bool:
    try:
        return importlib.util.find_spec("tensorflow") is not None
    except (ImportError, ValueError):  # ValueError: a module set to None in sys.modules
        return False


def import_tfds() -> Any:
    """tensorflow_datasets, or a UserError with the install hint. Planning needs only this: TFDS reads
    dataset_info.json / features.json without importing TensorFlow (which takes seconds)."""
    _quiet_tf_env()
    try:
        import tensorflow_datasets as tfds
    except ImportError:
        raise UserError(EXTRA_HINT) from None
    if not _tf_installed():
        raise UserError(EXTRA_HINT)
    return tfds


def import_tf() -> tuple[Any, Any]:
    """(tensorflow, tensorflow_datasets) for reading records, or a UserError with the install hint."""
    _quiet_tf_env()
    tfds = import_tfds()
    try:
        import tensorflow as tf
    except ImportError:
        raise UserError(EXTRA_HINT) from None
    try:  # this process only reads, one record at a time: no GPU, one thread (a worker is one core of the pool)
        tf.config.set_visible_devices([], "GPU")
        tf.config.threading.set_inter_op_parallelism_threads(1)
        tf.config.threading.set_intra_op_parallelism_threads(1)
    except (RuntimeError, ValueError):  # TF already initialised in this process (e.g. inline in a test): keep it
        pass
    import absl.logging

    absl.logging.set_verbosity(absl.logging.ERROR)
    return tf, tfds


@lru_cache(maxsize=64)
def open_builder(builder_dir: str) -> Any:
    """The TFDS builder of one prepared dataset version directory (cached per process)."""
    return import_tfds().builder_from_directory(builder_dir)


def _join(base: str, *parts: str) -> str:
    return "/".join([base.rstrip("/"), *parts])


@dataclass(frozen=True)
class FoundDataset:
    name: str
    version: str
    builder_dir: str


def _version_key(v: str) -> tuple:
    return tuple(int(p) if p.isdigit() else 0 for p in v.split("."))


def scan_data_dir(data_dir: str, prefer: dict[str, str] | None = None) -> dict[str, FoundDataset]:
    """Every `<name>/<version>/dataset_info.json` under data_dir: per name the preferred (catalog) version
    when present, else the newest."""
    import_tfds()
    if "://" in data_dir:  # gs://... and other remote file systems: through TensorFlow's gfile
        tf, _ = import_tf()
        isdir, glob = tf.io.gfile.isdir, tf.io.gfile.glob
    else:  # local: no TensorFlow import needed just to plan
        isdir, glob = os.path.isdir, globlib.glob
    if not isdir(data_dir):
        raise UserError(f"--data-dir {data_dir} is not a directory")
    versions: dict[str, dict[str, str]] = {}
    for info in sorted(glob(_join(data_dir, "*", "*", "dataset_info.json"))):
        version_dir = info.rsplit("/", 1)[0]
        name, version = version_dir.rsplit("/", 2)[-2:]
        versions.setdefault(name, {})[version] = version_dir
    if not versions:
        raise UserError(f"--data-dir {data_dir} holds no TFDS datasets (expected <name>/<version>/dataset_info.json)")
    found = {}
    for name, by_version in versions.items():
        want = (prefer or {}).get(name)
        version = want if want in by_version else max(by_version, key=_version_key)
        found[name] = FoundDataset(name, version, by_version[version])
    return found


def select_datasets(
    requested: str, catalog: dict[str, DatasetSpec], found: dict[str, FoundDataset]
) -> list[tuple[DatasetSpec, FoundDataset]]:
    """Resolve --datasets (`language` or a comma list) against the catalog and what --data-dir holds."""
    names = [n.strip() for n in requested.split(",") if n.strip()]
    if not names:
        raise UserError("--datasets is empty; give `language` or comma-separated dataset names")
    if LANGUAGE in names:  # `language` expands to the subset's datasets that the data dir holds
        subset = [n for n, s in catalog.items() if s.language_subset and n in found]
        if not subset and names == [LANGUAGE]:
            raise UserError(f"the data dir holds none of the {sum(s.language_subset for s in catalog.values())} "
                            f"language-annotated Open X datasets (found: {', '.join(sorted(found))})")
        names = [m for n in names for m in (subset if n == LANGUAGE else [n])]
    unknown = [n for n in names if n not in catalog]
    if unknown:
        raise UserError(f"unknown Open X dataset(s): {', '.join(unknown)} (see manifests/openx.yaml; "
                        "--list shows what the data dir holds)")
    missing = [n for n in names if n not in found]
    if missing:
        raise UserError(f"dataset(s) not in the data dir: {', '.join(missing)}")
    return [(catalog[n], found[n]) for n in dict.fromkeys(names)]


def feature_paths(features: Any, prefix: str = "") -> set[str]:
    """Flattened feature paths (`steps/observation/image`, ...) of a TFDS FeaturesDict, without TensorFlow."""
    tfds = import_tfds()
    node = features
    while isinstance(node, tfds.features.Sequence | tfds.features.Dataset):
        node = node.feature
    if not isinstance(node, tfds.features.FeaturesDict):
        return {prefix.rstrip("/")}
    out: set[str] = set()
    for key in node.keys():
        out |= feature_paths(node[key], f"{prefix}{key}/")
    return out


def feature_at(features: Any, path: str) -> Any:
    """The feature connector at a flattened path (looking through the steps Dataset)."""
    tfds = import_tfds()
    node = features
    for part in path.split("/"):
        while isinstance(node, tfds.features.Sequence | tfds.features.Dataset):
            node = node.feature
        node = node[part]
    return node


def check_keys(spec: DatasetSpec, builder: Any) -> None:
    """A dataset must have its configured camera (an encoded image) and instruction (else a UserError)."""
    keys = feature_paths(builder.info.features)
    for path in (spec.image_path, spec.instruction_path):
        if path not in keys:
            raise UserError(f"{spec.name}: feature {path} (from manifests/openx.yaml) is not in its features.json; "
                            f"it has: {', '.join(sorted(k for k in keys if k.startswith('steps/')))}")
    image = feature_at(builder.info.features, spec.image_path)
    if not isinstance(image, import_tfds().features.Image) or image.shape[-1] not in (1, 3, None):
        raise UserError(f"{spec.name}: {spec.image_path} is not an RGB image feature ({type(image).__name__})")


@dataclass(frozen=True)
class FilePlan:
    dataset: str
    version: str
    split: str
    path: str
    episodes: int


def plan_files(spec: DatasetSpec, found: FoundDataset) -> list[FilePlan]:
    """One entry per TFRecord file of every split, in split then shard order (from dataset_info.json)."""
    builder = open_builder(found.builder_dir)
    check_keys(spec, builder)
    plans = []
    for split in sorted(builder.info.splits.keys()):
        info = builder.info.splits[split]
        lengths = list(info.shard_lengths) or [None] * len(info.filepaths)
        for path, n in zip(info.filepaths, lengths, strict=True):
            plans.append(FilePlan(spec.name, found.version, split, str(path), int(n or 0)))
    return plans


@dataclass(frozen=True)
class Options:
    """Per-run conversion options that every unit needs (and that define the output)."""

    frames: int = 48
    resolution: int = 224
    aspect: str = "crop"
    val_fraction: float = 0.0


def make_units(plans: list[FilePlan], catalog: dict[str, DatasetSpec], opts: Options) -> list[WorkUnit]:
    units = []
    for i, p in enumerate(plans):
        s = catalog[p.dataset]
        payload = {
            "dataset": p.dataset, "version": p.version, "split": p.split, "file": p.path, "episodes": p.episodes,
            "image_key": s.image_key, "instruction_path": s.instruction_path,
            "instruction_encoding": s.instruction_encoding, "channel_order": s.channel_order,
            "embodiment": s.embodiment, "fps": s.fps, "frames": opts.frames, "resolution": opts.resolution,
            "aspect": opts.aspect, "val_fraction": opts.val_fraction,
        }
        units.append(WorkUnit(index=i, uid=f"{p.dataset}/{p.version}/{p.path.rsplit('/', 1)[-1]}", payload=payload))
    return units


# ------------------------------------------------------------------------------------------ per episode


def decode_instruction(values: np.ndarray, encoding: str) -> str | None:
    """The first non-empty instruction of an episode's per-step values."""
    if encoding == "char_codes":  # language_table: int32[512] of Unicode code points, zero-padded
        for row in np.asarray(values).reshape(len(values), -1):
            codes = row.tolist()
            end = codes.index(0) if 0 in codes else len(codes)
            text = "".join(chr(c) for c in codes[:end]).strip()
            if text:
                return text
        return None
    for v in values:
        text = (v.decode("utf-8", errors="replace") if isinstance(v, bytes) else str(v)).strip()
        if text:
            return text
    return None


def _draft_size(w: int, h: int, res: int, aspect: str) -> tuple[int, int]:
    """Smallest (w, h) the decoder may shrink to while the crop/pad still has >= res pixels."""
    scale = res / (min(w, h) if aspect == "crop" else max(w, h))
    return max(1, int(np.ceil(w * scale))), max(1, int(np.ceil(h * scale)))


def decode_frame(data: bytes, res: int, aspect: str, bgr: bool) -> np.ndarray:
    """Encoded JPEG/PNG -> res x res RGB: centre crop of the short side (crop) or black borders (pad).

    Bilinear (antialiased when shrinking, as PIL does) rather than bicubic: a third cheaper per frame, and
    these are mild downscales (the JPEG decoder already shrinks large frames by powers of two)."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format == "JPEG":
                im.draft("RGB", _draft_size(*im.size, res, aspect))
            im = im.convert("RGB")
    except Exception as exc:  # PIL raises many types on bad data
        raise DataError(f"undecodable image ({type(exc).__name__})") from None  # no object repr: stable manifest
    arr = to_square(im, res, aspect, Image.Resampling.BILINEAR)
    return arr[..., ::-1].copy() if bgr else arr


def output_split(key: str, val_fraction: float) -> str:
    """train, or val for a deterministic val_fraction of keys (by key hash)."""
    if val_fraction <= 0:
        return "train"
    h = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2**64
    return "val" if h < val_fraction else "train"


def shard_number(file_name: str) -> str:
    """`<name>-<split>.tfrecord-00012-of-01024` -> `00012`: keys stay short (tar member names are limited to 100
    characters) yet unique, since dataset and split are in the key already."""
    m = re.search(r"\.tfrecord-(\d+)-of-\d+$", file_name)
    return m.group(1) if m else re.sub(r"[^A-Za-z0-9]+", "-", file_name)[-24:]


def episode_from_features(
    images: np.ndarray, instructions: np.ndarray, p: dict[str, Any], index_in_file: int
) -> Episode:
    """One Episode from an episode's per-step encoded images and instruction values (DataError if bad)."""
    stem = p["file"].rsplit("/", 1)[-1]
    key = make_key(SOURCE, p["dataset"], p["split"], f"{shard_number(stem)}-{index_in_file}")
    num_steps = len(images)
    if num_steps == 0:
        raise DataError(f"no steps with {p['image_key']}")
    caption = decode_instruction(instructions, p["instruction_encoding"]) if len(instructions) else None
    if caption is None:
        raise DataError("no instruction")
    idx = storage_indices(num_steps, p["frames"])
    cache: dict[int, np.ndarray] = {}
    for s in idx.tolist():
        if s not in cache:
            try:
                cache[s] = decode_frame(images[s], p["resolution"], p["aspect"], p["channel_order"] == "bgr")
            except DataError as exc:
                raise DataError(f"step {s}: {exc}") from None
    frames = np.stack([cache[s] for s in idx.tolist()])
    return Episode(
        key=key, source=SOURCE, dataset=p["dataset"], split=output_split(key, p["val_fraction"]), caption=caption,
        success=True, task=p["dataset"], frames=frames, frame_steps=idx.tolist(), num_steps=num_steps,
        fps=float(p["fps"]), embodiment=p["embodiment"], camera=p["image_key"],
        extra={"rlds_split": p["split"], "version": p["version"], "file": stem, "index_in_file": index_in_file,
               "instruction_path": p["instruction_path"]},
    )


def parse_spec(builder: Any, p: dict[str, Any]) -> dict[str, Any]:
    """The tf.io parse spec of just the camera and instruction features (the builder's own spec)."""
    full = builder.info.features.tf_example_spec
    return {k: full[k] for k in (f"steps/observation/{p['image_key']}", p["instruction_path"])}


def _reject(writer: UnitWriter, dataset: str, item: str, reason: str) -> None:
    """writer.reject, tagged with the dataset so the manifest counts skips per dataset."""
    writer.reject(item, reason)
    writer.rejected[-1]["dataset"] = dataset


def ingest_file(unit: WorkUnit, writer: UnitWriter) -> None:
    """Unit function: every episode of one TFRecord file -> writer (bad ones -> writer.reject)."""
    tf, _ = import_tf()
    p = unit.payload
    builder = open_builder(p["file"].rsplit("/", 1)[0])
    spec = parse_spec(builder, p)
    image_path = f"steps/observation/{p['image_key']}"
    stem = p["file"].rsplit("/", 1)[-1]
    records = iter(tf.data.TFRecordDataset(p["file"]))
    i = 0
    while True:
        try:
            raw = next(records)
        except StopIteration:
            break
        except tf.errors.OpError as exc:  # truncated or corrupt record: the rest of the file is unreadable
            _reject(writer, p["dataset"], f"{p['dataset']}/{stem}#{i}+",
                    f"corrupt record ({type(exc).__name__}); rest of file skipped")
            break
        item = f"{p['dataset']}/{stem}#{i}"
        try:
            ex = tf.io.parse_single_example(raw, spec)
            ep = episode_from_features(ex[image_path].numpy(), ex[p["instruction_path"]].numpy(), p, i)
        except tf.errors.OpError as exc:
            _reject(writer, p["dataset"], item, f"unparseable episode ({type(exc).__name__})")
        except DataError as exc:
            _reject(writer, p["dataset"], item, str(exc))
        else:
            writer.add(ep)
        i += 1


# ---------------------------------------------------------------------------------------------- --list


def describe(data_dir: str, catalog: dict[str, DatasetSpec], requested: str | None) -> str:
    """What --data-dir holds and what a run with --datasets would read (from dataset_info.json only)."""
    found = scan_data_dir(data_dir, {n: s.version for n, s in catalog.items()})
    chosen: set[str] = set()
    if requested:
        chosen = {s.name for s, _ in select_datasets(requested, catalog, found)}
    lines = [f"{data_dir}: {len(found)} dataset(s)"]
    total_files = total_eps = 0
    for name, f in sorted(found.items()):
        spec = catalog.get(name)
        builder = open_builder(f.builder_dir)
        splits = {k: builder.info.splits[k] for k in sorted(builder.info.splits.keys())}
        files = sum(len(s.filepaths) for s in splits.values())
        eps = sum(int(s.num_examples) for s in splits.values())
        status = ("not in catalog" if spec is None else
                  "read" if name in chosen else
                  "language subset" if spec.language_subset else "catalog (not language subset)")
        if name in chosen:
            total_files += files
            total_eps += eps
        split_txt = ", ".join(f"{k}={int(s.num_examples)}" for k, s in splits.items())
        lines.append(f"  {name} {f.version}: {files} file(s), {eps} episode(s) [{split_txt}] - {status}")
    if requested:
        lines.append(f"would read {len(chosen)} dataset(s), {total_files} file(s), {total_eps} episode(s)")
    return "\n".join(lines)
