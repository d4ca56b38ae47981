"""LeRobot datasets (codebase v3.0 written; v2.x and v3.0 read) without the `lerobot` package.

`layout` (paths and names the three agree on), `writer.LeRobotSink` (the `--format lerobot` sink),
`reader.LeRobotEpisodes` (random access, decodes only the sampled frames), `validate.validate_lerobot`
(checks a written dataset against its manifest), `video` (MP4 encode/decode), `stats` (meta/stats.json),
`training` (the episodes as the trainer streams them); `FORMAT` registers them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlcdata.formats import StorageFormat

DATA_FILES = "data/*/*.parquet"


def card_header(manifest: dict[str, Any]) -> dict[str, Any]:
    return {"configs": [{"config_name": "default", "data_files": DATA_FILES}]}


def _sink(**options: Any) -> Any:
    from vlcdata.formats.lerobot.writer import LeRobotSink

    return LeRobotSink(**options)


def _sample(directory: Path, manifest: dict[str, Any], n: int) -> Any:
    from vlcdata.formats.lerobot.stored import iter_stored_lerobot

    return iter_stored_lerobot(directory, limit=n)


def _validate(directory: Path, manifest: dict[str, Any], quiet: bool) -> list[str]:
    from vlcdata.formats.lerobot.validate import validate_lerobot

    return validate_lerobot(directory, manifest, quiet=quiet)


def _training(source: Any, **options: Any) -> Any:
    from vlcdata.formats.lerobot.training import training

    return training(source, **options)


FORMAT = StorageFormat(name="lerobot", make_sink=_sink, sample_episodes=_sample, validate=_validate,
                       card_header=card_header, even_sides=True, training=_training)
