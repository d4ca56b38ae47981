"""The Hugging Face `datasets` schema of a sample's KEY.json, for the dataset card.

`datasets` 4.x casts every streamed sample to the declared features and refuses a struct field that is not
declared (5.x drops it). The Episode fields are declared from their types (`metadata_schema`); `extra` is
free-form per source, so the writer records the JSON types it saw (`json_type`, merged per shard with
`merge_types`, kept in the manifest's shard entries as `extra_types`) and the card declares their union.

Type descriptions are JSON: "null", "bool", "int64", "float64", "string", {"list": T}, {"struct": {k: T}}
or "mixed" (values of incompatible types: left undeclared).
"""

from __future__ import annotations

import types
import typing
from typing import Any

MIXED = "mixed"
_HF_DTYPES = {str: "string", bool: "bool", int: "int64", float: "float64"}


def json_type(value: Any) -> Any:
    """The type description of one JSON value."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int64"
    if isinstance(value, float):
        return "float64"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        item: Any = "null"
        for v in value:
            item = merge_types(item, json_type(v))
        return {"list": item}
    if isinstance(value, dict):
        return {"struct": {str(k): json_type(v) for k, v in sorted(value.items())}}
    return MIXED


def merge_types(a: Any, b: Any) -> Any:
    """The narrowest description both values fit (null fits anything, an int fits a float)."""
    if a == "null" or a == b:
        return b
    if b == "null":
        return a
    if isinstance(a, str) and isinstance(b, str) and {a, b} == {"int64", "float64"}:
        return "float64"
    if isinstance(a, dict) and isinstance(b, dict):
        if "list" in a and "list" in b:
            return {"list": merge_types(a["list"], b["list"])}
        if "struct" in a and "struct" in b:
            keys = sorted(set(a["struct"]) | set(b["struct"]))
            return {"struct": {k: merge_types(a["struct"].get(k, "null"), b["struct"].get(k, "null")) for k in keys}}
    return MIXED


def _declared(t: Any) -> Any:
    """A type description as a `datasets` YAML feature body, or None where it cannot be declared."""
    if t == MIXED:
        return None
    if t == "null":  # only nulls seen: any declared type accepts them
        return {"dtype": "string"}
    if isinstance(t, str):
        return {"dtype": t}
    if "list" in t:
        inner = _declared(t["list"])
        return None if inner is None else {"sequence": inner.get("dtype", inner)}
    fields = [f for k, sub in t["struct"].items() if (f := feature(k, sub)) is not None]
    return {"struct": fields}


def feature(name: str, t: Any) -> dict[str, Any] | None:
    """One named YAML feature from a type description (None: not declarable)."""
    body = _declared(t)
    return None if body is None else {"name": name, **body}


def hint_type(kind: Any) -> Any:
    """The type description of an Episode field's type hint (`str | None` is a nullable str)."""
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and len(args) == 1:
        kind = args[0]
    if typing.get_origin(kind) is list:
        inner = hint_type(typing.get_args(kind)[0])
        return None if inner is None else {"list": inner}
    return _HF_DTYPES.get(kind)
