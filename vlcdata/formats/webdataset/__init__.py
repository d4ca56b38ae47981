"""WebDataset shards: `{split}-{unit:06d}.tar`, one sample per episode (KEY.json + KEY.fNNN.jpg).

`writer` (the sink), `reader` (the project's one tar reader; `tarscan` its fast path for local shards),
`validate`, `training` (the shards as the trainer streams them); `FORMAT` registers them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlcdata.core.episode import metadata_schema
from vlcdata.formats import StorageFormat
from vlcdata.formats.webdataset.schema import feature, hint_type, merge_types

SHARD_PATTERN = "{split}-*.tar"
STREAM_FIELDS = ("__key__", "__url__")  # what `datasets` adds to every WebDataset sample (declared: 4.x checks)


def metadata_features(extra_type: Any = None) -> list[dict[str, Any]]:
    """KEY.json's declared schema, derived from the Episode fields. Declared so `datasets.load_dataset(DIR)`
    does not infer types from the first sample (a failure's null caption would fix the column type to null).
    `extra` varies by source: declared from the types the writer saw (`extra_type`), when known."""
    out = []
    for name, kind in metadata_schema():
        t = extra_type if name == "extra" else hint_type(kind)
        if t is not None and (f := feature(name, t)) is not None:
            out.append(f)
    return out


def shards_extra_type(manifest: dict[str, Any]) -> Any:
    """The union of the shards' `extra` types; None if a shard predates their recording."""
    t: Any = "null"
    for shard in manifest["shards"]:
        if "extra_types" not in shard:
            return None
        t = merge_types(t, shard["extra_types"])
    return t if t != "null" else None


def card_header(manifest: dict[str, Any]) -> dict[str, Any]:
    from vlcdata.formats.webdataset.writer import frame_member

    k = int(manifest.get("frames", {}).get("stored_frames") or 0)
    features = [*[{"name": n, "dtype": "string"} for n in STREAM_FIELDS],
                {"name": "json", "struct": metadata_features(shards_extra_type(manifest))},
                *[{"name": frame_member("", i).lstrip("."), "dtype": "image"} for i in range(k)]]
    return {
        "configs": [{"config_name": "default", "data_files": [
            {"split": s, "path": SHARD_PATTERN.format(split=s)} for s in sorted(manifest["by_split"])]}],
        "dataset_info": {"features": features},
    }


def _sink(**options: Any) -> Any:
    from vlcdata.formats.webdataset.writer import WebDatasetSink

    return WebDatasetSink(**options)


def _sample(directory: Path, manifest: dict[str, Any], n: int) -> Any:
    from vlcdata.formats.webdataset.reader import sample_episodes

    return sample_episodes(directory, manifest, n)


def _validate(directory: Path, manifest: dict[str, Any], quiet: bool) -> list[str]:
    from vlcdata.formats.webdataset.validate import validate_webdataset

    return validate_webdataset(directory, manifest, quiet=quiet)


def _training(source: Any, **options: Any) -> Any:
    from vlcdata.formats.webdataset.training import training

    return training(source, **options)


FORMAT = StorageFormat(
    name="webdataset", make_sink=_sink, sample_episodes=_sample, validate=_validate, card_header=card_header,
    training=_training,
    card_note="Each sample of a `{split}-NNNNNN.tar` shard is `KEY.json` (caption, success, task, frame_steps; "
              "where the source has them, `action` and `state`: one row per stored frame, the action taken at "
              "that frame's step) plus `KEY.f000.jpg` ... one JPEG per stored frame.\n",
)
