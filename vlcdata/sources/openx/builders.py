"""TensorFlow Datasets access for Open X: lazy TF imports, builders, what a data dir holds, feature paths.

TensorFlow is imported lazily, only by functions that need it (the `openx` extra); planning reads
dataset_info.json / features.json through TFDS without importing TensorFlow (which takes seconds).
"""

from __future__ import annotations

import glob as globlib
import importlib.util
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from vlcdata.core import limits, safejson
from vlcdata.core.errors import DataError, UserError

EXTRA_HINT = "Open X ingest needs TensorFlow and tensorflow-datasets: pip install '.[openx]'"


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


def check_metadata(builder_dir: str) -> None:
    """dataset_info.json and features.json are data: read them with the bounded JSON reader first (deep
    nesting, 5000-digit numbers), and count the shards they list against `shards_listed`, before TFDS
    parses them (20 MB listing 2M shards plans for minutes). UserError, one line, naming the file."""
    if "://" in builder_dir:  # remote: TFDS reads them through gfile (the bounds apply to local copies)
        return
    cap = limits.current().shards_listed
    for name in ("dataset_info.json", "features.json"):
        path = os.path.join(builder_dir, name)
        if not os.path.isfile(path):
            continue
        try:
            doc = safejson.load_file(Path(path))
        except DataError as exc:
            raise UserError(str(exc)) from None
        if not isinstance(doc, dict):
            raise UserError(f"{path}: not a JSON object")
        if name == "dataset_info.json":
            splits = doc.get("splits") or []
            shards = sum(len(s.get("shardLengths") or []) for s in splits if isinstance(s, dict)) \
                if isinstance(splits, list) else 0
            if shards > cap:
                raise UserError(f"{path} lists {shards} shards, over the limit shards_listed={cap}")


@lru_cache(maxsize=64)
def open_builder(builder_dir: str) -> Any:
    """The TFDS builder of one prepared dataset version directory (cached per process); its metadata is
    checked first (`check_metadata`), and anything TFDS cannot make of it is one UserError line."""
    check_metadata(builder_dir)
    tfds = import_tfds()
    try:
        return tfds.builder_from_directory(builder_dir)
    except UserError:
        raise
    except Exception as exc:  # TFDS raises many types for bad metadata (unknown pythonClassName, ...)
        raise UserError(f"{builder_dir}: unreadable TFDS metadata ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None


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
