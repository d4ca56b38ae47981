"""Does a stored episode's metadata match the Episode record? (`vlcdata validate`, for every format.)

The expected fields and types come from `metadata_schema()`, so a new Episode field is checked without a
second list to keep in step. A field with a default in Episode may be missing (datasets written before it
existed); a field the record does not know, or a value of the wrong type, is a problem.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from functools import cache
from typing import Any

from vlcdata.core import limits
from vlcdata.core.episode import (
    FRAME_SHAPE_FIELDS,
    MAX_FPS,
    MAX_STEPS,
    SAFE_KEY,
    SAFE_SPLIT,
    Episode,
    InvalidEpisode,
    check_text,
    metadata_schema,
)

Check = Callable[[Any], "bool | None"]


@cache
def _checker(kind: Any) -> Check:
    """A function telling whether a value is of `kind`: True/False when `kind` is a type this check
    understands, None when it cannot tell (left alone). Built once per type: a KEY.json holds thousands of
    numbers (per-step actions and states), and the training loader checks every sample's."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        options = [_checker(a) for a in args]

        def union(value: Any) -> bool | None:
            results = [check(value) for check in options]
            return True if True in results else (None if None in results else False)
        return union
    if kind is type(None):
        return lambda value: value is None
    if kind is bool:
        return lambda value: isinstance(value, bool)
    if kind is int:
        return lambda value: isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return lambda value: isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is str:
        return lambda value: isinstance(value, str)
    if origin is list:
        inner = _checker(args[0]) if args else None
        if args and args[0] is float:  # the common bulk case (a row of numbers): the types in one C-level pass
            return lambda value: isinstance(value, list) and (set(map(type, value)) <= _NUMBERS
                                                             or all(inner(v) for v in value))

        def items(value: Any) -> bool:
            if not isinstance(value, list):
                return False
            return inner is None or False not in (inner(v) for v in value)
        return items
    if origin is dict or kind is dict:
        return lambda value: isinstance(value, dict)
    return lambda value: None


_NUMBERS = frozenset((int, float))  # exact types (bool, an int subclass, is not a number here)


def _matches(value: Any, kind: Any) -> bool | None:
    """True/False when `kind` is a type this check understands, None when it cannot tell (left alone)."""
    return _checker(kind)(value)


def _type_name(kind: Any) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


@cache
def _schema() -> tuple[dict[str, Any], frozenset[str]]:
    """(field -> type, the fields that may be missing), worked out once per process."""
    optional = frozenset(f.name for f in dataclasses.fields(Episode)
                         if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING)
    return dict(metadata_schema()), optional


def metadata_problems(meta: Any) -> list[str]:
    """What is wrong with one episode's metadata (`Episode.metadata()` shape); empty when it matches."""
    if not isinstance(meta, dict):
        return [f"metadata is a JSON {type(meta).__name__}, not an object with the Episode fields"]
    schema, optional = _schema()
    problems = []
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
    cap = limits.current().caption_bytes
    for name in ("caption", "task", "source", "dataset", "embodiment", "camera"):
        if meta.get(name) is not None:
            try:
                check_text(meta[name], name, cap)
            except InvalidEpisode as exc:
                problems.append(str(exc))
    steps = meta["num_steps"]
    if not 1 <= steps <= MAX_STEPS:
        problems.append(f"num_steps {steps} is not a step count in 1..{MAX_STEPS}")
    fps = meta["fps"]
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 <= fps <= MAX_FPS):
        problems.append(f"fps {fps!r} is not a frame rate in 0..{MAX_FPS:g} (0: unknown)")
    return problems
