"""Open X-Embodiment RLDS datasets as a source: `catalog` (curated camera / instruction per dataset, and
resolving --datasets), `features` (the same found in any builder's features.json), `builders` (TFDS
access, lazy TensorFlow), `episodes` (one RLDS episode -> Episode), `source` (units and the
Source), `listing` (`--list`)."""

from vlcdata.sources.openx.builders import EXTRA_HINT, FoundDataset, import_tf, import_tfds, open_builder, scan_data_dir
from vlcdata.sources.openx.catalog import (
    CATALOG_PATH,
    LANGUAGE,
    DatasetSpec,
    chosen_names,
    load_catalog,
    resolve_spec,
    select_datasets,
)
from vlcdata.sources.openx.episodes import SOURCE, decode_frame, decode_instruction, episode_from_features, parse_spec
from vlcdata.sources.openx.listing import describe
from vlcdata.sources.openx.source import FilePlan, OpenXSource, Options, plan_files

__all__ = ["CATALOG_PATH", "EXTRA_HINT", "LANGUAGE", "SOURCE", "DatasetSpec", "FilePlan", "FoundDataset",
           "OpenXSource", "Options", "chosen_names", "decode_frame", "decode_instruction", "describe",
           "episode_from_features", "import_tf", "import_tfds", "load_catalog", "open_builder", "parse_spec",
           "plan_files", "resolve_spec", "scan_data_dir", "select_datasets"]
