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

import numpy as np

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


_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_BRACKETS = b"[]{}"
_STRUCTURE = _BRACKETS + b'"\\' + b"bfnrtu/"  # what string removal needs: quotes, escapes and their letters
_ALL = bytes(range(256))
_NOT_STRUCTURE = bytes(c for c in _ALL if c not in _STRUCTURE)
_NOT_BRACKETS = bytes(c for c in _ALL if c not in _BRACKETS)
_STEP = np.zeros(256, dtype=np.int8)
_STEP[[ord("["), ord("{")]], _STEP[[ord("]"), ord("}")]] = 1, -1


def text_depth(data: bytes) -> int:
    """How deep the containers of a valid JSON text nest, from the text alone: strings removed, then the
    running count of open brackets (C-speed passes; walking the parsed object costs a Python step per value,
    and a KEY.json holds thousands)."""
    structure = data.translate(None, _NOT_STRUCTURE)  # digits, commas, spaces gone in one C pass
    brackets = _STRING.sub(b"", structure).translate(None, _NOT_BRACKETS)
    if not brackets:
        return 0
    return int(np.cumsum(_STEP[np.frombuffer(brackets, dtype=np.uint8)], dtype=np.int64).max())


def _utf8(data: str | bytes) -> bytes:
    """The text as UTF-8 (where a quote or backslash byte is always that character), as `json` decoded it."""
    if isinstance(data, str):
        return data.encode("utf-8", errors="surrogatepass")
    encoding = json.detect_encoding(data)
    return bytes(data) if encoding in ("utf-8", "utf-8-sig") else data.decode(encoding).encode("utf-8")


_NUMBER_CHARS = b"-+.eE0123456789"
_AS_DIGITS = bytes.maketrans(_ALL, bytes(ord("0") if c in _NUMBER_CHARS else ord(" ") for c in _ALL))


def _long_number(raw: bytes, max_digits: int) -> bool:
    """Whether the text holds a run of number characters longer than `max_digits` (a superset of the numbers
    the parser would see, so False means no number can be over the limit)."""
    return b"0" * (max_digits + 1) in raw.translate(_AS_DIGITS)


def loads(data: str | bytes, what: str) -> Any:
    """Parse one JSON document within the current limits; DataError (naming `what`) on anything wrong."""
    lim = limits.current()
    if len(data) > lim.json_bytes:
        raise DataError(f"{what}: {len(data)} bytes of JSON, over the limit json_bytes={lim.json_bytes}")
    try:
        raw = _utf8(data)
        if _long_number(raw, lim.json_number_digits):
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
    if text_depth(raw) > lim.json_depth:
        raise DataError(f"{what}: JSON nested deeper than {lim.json_depth} levels (limit json_depth)")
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
