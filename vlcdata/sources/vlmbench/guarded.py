"""The data-only globals a VLMbench pickle may call, each behind a check: numpy's array, dtype and scalar
rebuilders and a few builtins. Each is reached through `Guarded`, which checks the arguments (allocation sizes,
object dtypes, forged dtype states) before numpy or the builtin sees them; `data_globals` is their part of the
allowlist (`vlcdata.sources.vlmbench.safe_pickle`'s docstring has the whole list)."""

from __future__ import annotations

import codecs
import collections
import functools
import importlib
from typing import Any

import numpy as np

from vlcdata.core import limits
from vlcdata.sources.vlmbench.stand_ins import UnsafePickleError


def _numpy_attr(module_names: tuple[str, ...], name: str) -> Any:
    for mod_name in module_names:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:
            continue
        if hasattr(mod, name):
            return getattr(mod, name)
    raise ImportError(f"numpy has no {name}")


def _nbytes(shape: Any, dtype: Any) -> int:
    """Bytes an array of this shape and dtype needs; UnsafePickleError for anything but data shapes."""
    shape = _shape_of(tuple(shape) if isinstance(shape, list) else shape)
    dt = resolve_dtype(dtype)
    if dt.hasobject:
        raise UnsafePickleError("refused an object array (only numeric arrays are read from low_dim_obs.pkl)")
    n = dt.itemsize
    for d in shape:
        n *= d
    return n


def _check_alloc(nbytes: int, what: str) -> None:
    cap = limits.current().pickle_array_bytes
    if nbytes > cap:
        raise UnsafePickleError(f"refused {what} of {nbytes} bytes (over the limit pickle_array_bytes={cap})")


class DtypeSpec:
    """What the pickle's `numpy.dtype(...)` plus BUILD describe; `resolve_dtype` turns it into a real dtype."""

    __slots__ = ("code", "state", "resolved")

    def __init__(self, code: str) -> None:
        object.__setattr__(self, "code", code)
        object.__setattr__(self, "state", None)
        object.__setattr__(self, "resolved", None)  # the dtype rebuilt from the full description, once

    def __setstate__(self, state: Any) -> None:
        if self.state is not None or not isinstance(state, tuple) or len(state) not in (8, 9):
            raise UnsafePickleError("refused a dtype state that is not numpy's")
        object.__setattr__(self, "state", state)

    def __setattr__(self, name: str, value: Any) -> None:
        raise UnsafePickleError(f"refused setting {name} on a dtype")

    def __reduce__(self) -> Any:
        raise UnsafePickleError("a pickled dtype description is not picklable")


def _make_dtype_spec(obj: Any, *args: Any) -> DtypeSpec:
    _check_dtype(obj, *args)
    return DtypeSpec(obj)


@functools.lru_cache(maxsize=256)
def _plain_dtype(code: str) -> np.dtype:
    """The dtype of a plain type code ('<f4', 'b', 'S5'); object and structured codes refused."""
    _check_dtype(code)
    try:
        base = np.dtype(code)
    except (TypeError, ValueError):
        raise UnsafePickleError(f"refused dtype {code[:40]!r}") from None
    if base.hasobject:
        raise UnsafePickleError("refused an object array (only numeric arrays are read from low_dim_obs.pkl)")
    if base.names is not None or base.subdtype is not None:
        raise UnsafePickleError(f"refused dtype {code[:40]!r} (only plain type codes are rebuilt)")
    return base


def resolve_dtype(spec: Any, depth: int = 0) -> np.dtype:
    """A fresh numpy dtype built from a pickled description with numpy's checking constructor; object fields,
    inconsistent sizes and anything else numpy's own pickles never hold are refused (UnsafePickleError)."""
    if isinstance(spec, np.dtype):  # one rebuilt here already (a pickle cannot make others)
        return spec
    if isinstance(spec, str):
        return _plain_dtype(spec)
    if depth > 8:
        raise UnsafePickleError("refused a dtype nested deeper than 8 levels")
    if not isinstance(spec, DtypeSpec):
        raise UnsafePickleError(f"refused {type(spec).__name__} where a dtype belongs")
    base = _plain_dtype(spec.code)
    if spec.state is None:
        return base
    if spec.resolved is not None:  # a pickle shares one description among all its arrays
        return spec.resolved
    _, order, sub, names, fields, elsize, _align, _flags = spec.state[:8]
    if not isinstance(elsize, int) or not -1 <= elsize <= limits.current().pickle_array_bytes:
        raise UnsafePickleError("refused a dtype with a nonsense item size")
    try:
        if sub is not None:
            if not isinstance(sub, tuple) or len(sub) != 2:
                raise UnsafePickleError("refused a subarray dtype that is not numpy's")
            inner = resolve_dtype(sub[0], depth + 1)
            dt = np.dtype((inner, _shape_of(sub[1])))
        elif names is not None:
            if not isinstance(names, tuple) or not isinstance(fields, dict) or len(names) > 1024 \
                    or set(names) != set(fields) or not all(isinstance(n, str) for n in names):
                raise UnsafePickleError("refused a structured dtype whose fields are not numpy's")
            formats, offsets = [], []
            for n in names:
                f = fields[n]
                if not isinstance(f, tuple) or len(f) not in (2, 3) or not isinstance(f[1], int) \
                        or isinstance(f[1], bool):
                    raise UnsafePickleError(f"refused dtype field {n[:20]!r}")
                formats.append(resolve_dtype(f[0], depth + 1))
                offsets.append(f[1])
            dt = np.dtype({"names": list(names), "formats": formats, "offsets": offsets, "itemsize": elsize})
        else:
            dt = base.newbyteorder(order) if order in ("<", ">") and base.byteorder != "|" else base
    except (TypeError, ValueError) as exc:  # numpy's constructor refused the description (overlap, offset...)
        raise UnsafePickleError(f"refused dtype ({str(exc)[:80]})") from None
    if dt.hasobject:
        raise UnsafePickleError("refused an object array (a dtype with object fields; only numeric data is read)")
    if elsize not in (-1, dt.itemsize) and sub is None:
        raise UnsafePickleError(f"refused dtype {spec.code[:40]!r} of item size {elsize}, not {dt.itemsize}")
    object.__setattr__(spec, "resolved", dt)
    return dt


def _shape_of(shape: Any) -> tuple[int, ...]:
    if isinstance(shape, int):
        shape = (shape,)
    if not isinstance(shape, tuple) or len(shape) > 32 or \
            not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise UnsafePickleError(f"refused array shape {str(shape)[:60]}")
    return shape


class _PickledArray(np.ndarray):
    """What `_reconstruct` builds: an ndarray whose pickled state is checked before numpy applies it."""

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise UnsafePickleError("refused array state that is not numpy's")
        shape, dtype, data = state[-4], resolve_dtype(state[-3]), state[-1]
        state = (*state[:-3], dtype, *state[-2:])
        nbytes = _nbytes(shape, dtype)
        _check_alloc(nbytes, "an array")
        if not isinstance(data, (bytes, bytearray, str)) or len(data) != nbytes:
            raise UnsafePickleError(f"refused array data of {len(data) if hasattr(data, '__len__') else '?'} "
                                    f"bytes for {nbytes} bytes of shape {tuple(shape)}")
        super().__setstate__(state)


class Guarded:
    """An allowlisted function as a pickle sees it: called through `check(*args)`; BUILD refused."""

    __slots__ = ("name", "fn", "check")

    def __init__(self, name: str, fn: Any, check: Any = None) -> None:
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "fn", fn)
        object.__setattr__(self, "check", check)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.fn is None:
            raise UnsafePickleError(f"refused calling {self.name} (only a marker in numpy pickles)")
        if self.check is not None:
            self.check(*args, **kwargs)
        return self.fn(*args, **kwargs)

    def __setstate__(self, state: Any) -> None:
        raise UnsafePickleError(f"refused setting attributes on {self.name}")

    def __setattr__(self, name: str, value: Any) -> None:
        raise UnsafePickleError(f"refused setting {name} on {self.name}")

    def __reduce__(self) -> Any:
        raise UnsafePickleError(f"{self.name} is not picklable")


_NDARRAY_MARKER = Guarded("numpy.ndarray", None)


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """numpy's `_reconstruct(ndarray, shape, dtype)`, bounded, building a `_PickledArray`."""
    if subtype is not _NDARRAY_MARKER:
        raise UnsafePickleError("refused _reconstruct of anything but numpy.ndarray")
    dtype = resolve_dtype(dtype.decode("latin1") if isinstance(dtype, bytes) else dtype)
    _check_alloc(_nbytes(shape, dtype), "an array")
    return np.ndarray.__new__(_PickledArray, shape, dtype)


def _scalar(dtype: Any, data: Any = None) -> Any:
    dt = resolve_dtype(dtype)
    if dt.hasobject or not isinstance(data, (bytes, str)) or len(data) != dt.itemsize:
        raise UnsafePickleError("refused a numpy scalar that is not plain numeric data")
    return _numpy_attr(("numpy._core.multiarray", "numpy.core.multiarray"), "scalar")(dt, data)


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any = "C") -> Any:
    if not isinstance(buf, (bytes, bytearray, memoryview)) or order not in ("C", "F"):
        raise UnsafePickleError("refused _frombuffer without a byte buffer")
    dt = resolve_dtype(dtype)
    _check_alloc(_nbytes(shape, dt), "an array")
    return _numpy_attr(("numpy._core.numeric", "numpy.core.numeric"), "_frombuffer")(buf, dt, shape, order)


def _check_dtype(obj: Any, *args: Any) -> None:
    if not isinstance(obj, str) or len(obj) > 32 or any(not isinstance(a, (bool, int)) for a in args):
        raise UnsafePickleError(f"refused dtype {str(obj)[:40]!r}")


def _check_bytearray(*args: Any) -> None:
    if args and not isinstance(args[0], (bytes, str)):  # bytearray(10**9) allocates a GB from 30 bytes
        raise UnsafePickleError(f"refused bytearray({type(args[0]).__name__}); only bytes are rebuilt")


def _check_encode(obj: Any, encoding: str = "utf-8", *rest: Any) -> None:
    if not isinstance(obj, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError("refused _codecs.encode of anything but latin1 text")


def _check_iterable(*args: Any) -> None:
    if args and not isinstance(args[0], (list, tuple, set, frozenset)):
        raise UnsafePickleError("refused a set built from anything but a list")


def _check_complex(*args: Any) -> None:
    if not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        raise UnsafePickleError("refused complex of anything but numbers")


def _check_ordered_dict(*args: Any) -> None:
    if args and not isinstance(args[0], (list, tuple)):
        raise UnsafePickleError("refused OrderedDict built from anything but a list of pairs")


def data_globals() -> dict[tuple[str, str], Any]:
    """(module, name) -> guarded callable, for the numpy rebuilders (numpy 2's `numpy._core` and numpy 1's
    `numpy.core` spellings) and the data-only builtins."""
    multiarray = ("numpy._core.multiarray", "numpy.core.multiarray")
    numeric = ("numpy._core.numeric", "numpy.core.numeric")
    _numpy_attr(multiarray, "scalar"), _numpy_attr(numeric, "_frombuffer")  # this numpy has both
    scalar = Guarded("numpy scalar", _scalar)
    frombuffer = Guarded("numpy _frombuffer", _frombuffer)
    reconstruct = Guarded("numpy _reconstruct", _reconstruct)
    allowed: dict[tuple[str, str], Any] = {}
    for spelling in ("numpy._core", "numpy.core"):
        allowed[(f"{spelling}.multiarray", "_reconstruct")] = reconstruct
        allowed[(f"{spelling}.multiarray", "scalar")] = scalar
        allowed[(f"{spelling}.numeric", "_frombuffer")] = frombuffer
    allowed[("numpy", "ndarray")] = _NDARRAY_MARKER
    allowed[("numpy", "dtype")] = Guarded("numpy.dtype", _make_dtype_spec)
    allowed[("builtins", "set")] = Guarded("set", set, _check_iterable)
    allowed[("builtins", "frozenset")] = Guarded("frozenset", frozenset, _check_iterable)
    allowed[("builtins", "bytearray")] = Guarded("bytearray", bytearray, _check_bytearray)
    allowed[("builtins", "complex")] = Guarded("complex", complex, _check_complex)
    allowed[("builtins", "object")] = object  # only ever a marker argument of _reconstructor
    allowed[("collections", "OrderedDict")] = Guarded("OrderedDict", collections.OrderedDict, _check_ordered_dict)
    allowed[("_codecs", "encode")] = Guarded("_codecs.encode", codecs.encode, _check_encode)
    return allowed
