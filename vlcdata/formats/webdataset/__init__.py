"""WebDataset shards: `{split}-{unit:06d}.tar`, one sample per episode (KEY.json + KEY.fNNN.jpg).

`writer` (the sink), `reader` (the project's one tar reader), `validate`; `FORMAT` registers them.
"""

from __future__ import annotations

import types
import typing
from pathlib import Path
from typing import Any

from vlcdata.core.episode import metadata_schema
from vlcdata.formats import StorageFormat

SHARD_PATTERN = "{split}-*.tar"
_HF_DTYPES = {str: "string", bool: "bool", int: "int64", float: "float64"}


def _hf_feature(name: str, kind: Any) -> dict[str, Any] | None:
    """A Hugging Face `datasets` feature for one metadata field; None for free-form fields (dicts)."""
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and len(args) == 1:  # `str | None`: nullable
        kind = args[0]
    if typing.get_origin(kind) is list:
        return {"name": name, "sequence": _HF_DTYPES[typing.get_args(kind)[0]]}
    if kind in _HF_DTYPES:
        return {"name": name, "dtype": _HF_DTYPES[kind]}
    return None


def metadata_features() -> list[dict[str, Any]]:
    """KEY.json's declared schema, derived from the Episode fields. Declared so `datasets.load_dataset(DIR)`
    does not infer types from the first sample (a failure's null caption would fix the column type to null);
    `extra` varies by source and stays in the raw KEY.json only."""
    return [f for name, kind in metadata_schema() if (f := _hf_feature(name, kind)) is not None]


def card_header(manifest: dict[str, Any]) -> dict[str, Any]:
    from vlcdata.formats.webdataset.writer import frame_member

    k = int(manifest.get("frames", {}).get("stored_frames") or 0)
    features = [{"name": "json", "struct": metadata_features()},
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


FORMAT = StorageFormat(
    name="webdataset", make_sink=_sink, sample_episodes=_sample, validate=_validate, card_header=card_header,
    card_note="Each sample of a `{split}-NNNNNN.tar` shard is `KEY.json` (caption, success, task, frame_steps) "
              "plus `KEY.f000.jpg` ... one JPEG per stored frame.\n",
)
