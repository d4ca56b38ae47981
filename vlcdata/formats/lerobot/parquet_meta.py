"""The schema metadata LeRobot's own tools put on its parquet files, so `datasets` and pandas read ours alike.

`tasks.parquet` is what pandas writes for a frame indexed by the task string; the data files carry the
`huggingface` (datasets.Features) description of their columns.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa

# The pandas release whose `pandas` metadata layout tasks.parquet reproduces. A constant, not the installed
# pandas (pandas is no dependency of writing, and the same arguments must give the same bytes everywhere).
PANDAS_METADATA_VERSION = "2.2.3"


def tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes it: the task string is the (unnamed) index."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": PANDAS_METADATA_VERSION,
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def hf_metadata(features: dict[str, dict[str, Any]], columns: list[str]) -> bytes:
    """The `huggingface` schema metadata (datasets.Features) LeRobot's own writer puts on data files."""
    hf: dict[str, Any] = {}
    for name in columns:
        value = {"dtype": features[name]["dtype"], "_type": "Value"}
        width = int(np.prod(features[name]["shape"]))
        hf[name] = {"feature": value, "length": width, "_type": "List"} if width > 1 else value
    return json.dumps({"info": {"features": hf}}).encode()
