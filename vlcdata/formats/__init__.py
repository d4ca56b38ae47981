"""Storage formats, one package each (writer, reader, validator, training episodes side by side), behind one registry.

Everything that differs between formats is a field of `StorageFormat`; code that handles "a dataset"
(the pipeline, `validate`, the card) asks `get_format(manifest["storage"])` and never branches on the name.
A format's package is imported only when it is used (`--help` stays fast; PyAV and pyarrow load only for
LeRobot). A new format is a new package with a `FORMAT` and its name in `FORMATS`; its `training` entry is what
the critic's trainer streams (`vlcmodel.data.streams` asks the registry for it and never branches on the name).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlcdata.core.errors import UserError
from vlcdata.formats.base import Sink, StoredEpisode

FORMATS = ("webdataset", "lerobot")


@dataclass(frozen=True)
class StorageFormat:
    name: str
    make_sink: Callable[..., Sink]  # (**options) -> the sink that writes this format
    sample_episodes: Callable[[Path, dict[str, Any], int], Iterator[StoredEpisode]]  # a few, for the card
    validate: Callable[[Path, dict[str, Any], bool], list[str]]  # (dir, manifest, quiet) -> problems
    card_header: Callable[[dict[str, Any]], dict[str, Any]]  # the card's `configs` (+ `dataset_info`) entries
    card_note: str | None = None  # a sentence for the card about the files
    even_sides: bool = False  # frames need even height and width (yuv420p video)
    # (source, *, train, seed, split_nodes, shuffle_buffer, camera, option) -> the training episodes: `units` (how
    # many pieces processes and workers split, None for random access), `check_world(world)`, `stored_features`
    # and `items(epoch, rank, world, worker, workers, reject)` yielding (metadata, stored frames,
    # fetch(positions, size)); torch-free
    training: Callable[..., Any] | None = None


def get_format(name: str) -> StorageFormat:
    """The registered format `name` (UserError for an unknown one, e.g. from a hand-edited manifest)."""
    if name not in FORMATS:
        raise UserError(f"unknown storage format {name!r}; this vlcdata knows {', '.join(FORMATS)}")
    return importlib.import_module(f"vlcdata.formats.{name}").FORMAT


def check_format(name: str, resolution: int | None = None) -> None:
    """For CLI options: a one-line error naming the choices, or what the format needs of --resolution."""
    if name not in FORMATS:
        raise UserError(f"unknown --format {name!r}; choose {' or '.join(FORMATS)}")
    if resolution is not None and resolution % 2 and get_format(name).even_sides:
        raise UserError(f"--format {name} needs an even --resolution (yuv420p video)")


def make_sink(name: str, **options: Any) -> Sink:
    """The sink for an output format name (`webdataset` or `lerobot`)."""
    return get_format(name).make_sink(**options)
