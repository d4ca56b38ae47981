"""Does a stored episode's metadata match the Episode record? (`vlcdata validate`, for every format.)

The expected fields and types come from `metadata_schema()`, so a new Episode field is checked without a
second list to keep in step. A field with a default in Episode may be missing (datasets written before it
existed); a field the record does not know, or a value of the wrong type, is a problem.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from vlcdata.core.episode import FRAME_SHAPE_FIELDS, SAFE_KEY, SAFE_SPLIT, Episode, metadata_schema


def _matches(value: Any, kind: Any) -> bool | None:
    """True/False when `kind` is a type this check understands, None when it cannot tell (left alone)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        results = [_matches(value, a) for a in args]
        return True if True in results else (None if None in results else False)
    if kind is type(None):
        return value is None
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is str:
        return isinstance(value, str)
    if origin is list:
        if not isinstance(value, list):
            return False
        inner = [_matches(v, args[0]) for v in value] if args else []
        return False if False in inner else True
    if origin is dict or kind is dict:
        return isinstance(value, dict)
    return None


def _type_name(kind: Any) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


def metadata_problems(meta: Any) -> list[str]:
    """What is wrong with one episode's metadata (`Episode.metadata()` shape); empty when it matches."""
    if not isinstance(meta, dict):
        return [f"metadata is a JSON {type(meta).__name__}, not an object with the Episode fields"]
    optional = {f.name for f in dataclasses.fields(Episode)
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING}
    problems = []
    schema = dict(metadata_schema())
    missing = [name for name in schema if name not in meta and name not in optional]
    if missing:
        more = ", ..." if len(missing) > 5 else ""
        problems.append(f"missing field {missing[0]}" if len(missing) == 1 else
                        f"missing {len(missing)} fields ({', '.join(missing[:5])}{more})")
    for name, kind in schema.items():
        if name in meta and _matches(meta[name], kind) is False:
            problems.append(f"field {name} is {type(meta[name]).__name__}, expected {_type_name(kind)}")
    unknown = sorted(set(meta) - set(schema))
    if unknown:
        problems.append(f"unknown field{'s' if len(unknown) > 1 else ''} {', '.join(map(str, unknown[:5]))}")
    if problems:
        return problems
    if not SAFE_KEY.match(meta["key"]):
        problems.append(f"key {meta['key'][:80]!r} is not a safe name")
    if not SAFE_SPLIT.match(meta["split"]):
        problems.append(f"split {meta['split'][:80]!r} is not a safe name")
    n = meta.get("num_frames")
    if n is not None and len(meta["frame_steps"]) != n:
        problems.append(f"{len(meta['frame_steps'])} frame_steps for num_frames {n}")
    if any(meta.get(k) is not None and meta[k] < 1 for k in FRAME_SHAPE_FIELDS):
        problems.append("num_frames, height and width must be >= 1")
    if meta["caption"] is not None and not meta["caption"].strip():
        problems.append("empty caption (a failure has caption null)")
    return problems
