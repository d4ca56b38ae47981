"""JSON read from data or from a dataset directory, bounded: size, nesting and number length.

Python's `json` raises RecursionError on deep nesting and ValueError on integers over 4,300 digits; both
escaped as tracebacks. `loads` turns every way a document can be bad into one `DataError` that names it,
so callers decide: a bad item is rejected, a bad manifest is a one-line error, a bad done record is redone.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from vlcdata.core import limits
from vlcdata.core.errors import DataError


class _NumberTooLong(Exception):
    pass


def _checked(convert: Any, max_digits: int) -> Any:
    def parse(text: str) -> Any:
        if len(text) > max_digits:
            raise _NumberTooLong(len(text))
        return convert(text)

    return parse


def check_depth(obj: Any, max_depth: int, what: str) -> None:
    """DataError when containers nest deeper than `max_depth` (iterative: no recursion of our own)."""
    stack = [(obj, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > max_depth:
            raise DataError(f"{what}: JSON nested deeper than {max_depth} levels (limit json_depth)")
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values() if isinstance(v, (dict, list)))
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node if isinstance(v, (dict, list)))


def _long_number(data: str | bytes, max_digits: int) -> bool:
    """Whether the text holds a run of number characters longer than `max_digits` (a superset of the numbers
    the parser would see, so False means no number can be over the limit)."""
    if isinstance(data, str):
        return re.search(f"[-+.eE0-9]{{{max_digits + 1},}}", data) is not None
    return re.search(f"[-+.eE0-9]{{{max_digits + 1},}}".encode(), data) is not None


def loads(data: str | bytes, what: str) -> Any:
    """Parse one JSON document within the current limits; DataError (naming `what`) on anything wrong."""
    lim = limits.current()
    if len(data) > lim.json_bytes:
        raise DataError(f"{what}: {len(data)} bytes of JSON, over the limit json_bytes={lim.json_bytes}")
    try:
        if _long_number(data, lim.json_number_digits):
            obj = json.loads(data, parse_int=_checked(int, lim.json_number_digits),
                             parse_float=_checked(float, lim.json_number_digits))
        else:  # no number can be over the limit: the C parser alone (a KEY.json holds thousands of numbers)
            obj = json.loads(data)
    except _NumberTooLong as exc:
        raise DataError(f"{what}: a JSON number of {exc.args[0]} characters, over the limit "
                        f"json_number_digits={lim.json_number_digits}") from None
    except RecursionError:
        raise DataError(f"{what}: JSON nested deeper than {lim.json_depth} levels (limit json_depth)") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{what}: invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise DataError(f"{what}: invalid JSON ({type(exc).__name__})") from None
    check_depth(obj, lim.json_depth, what)
    return obj


def load_file(path: Path, what: str | None = None) -> Any:
    """`loads` of a file, refusing an oversized one before reading it; DataError if unreadable."""
    path = Path(path)
    what = what or str(path)
    lim = limits.current()
    try:
        size = path.stat().st_size
        if size > lim.json_bytes:
            raise DataError(f"{what}: {size} bytes of JSON, over the limit json_bytes={lim.json_bytes}")
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{what}: unreadable ({exc.strerror})") from None
    return loads(data, what)
