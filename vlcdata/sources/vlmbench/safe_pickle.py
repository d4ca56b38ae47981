"""Read RLBench/VLMbench `low_dim_obs.pkl` files without RLBench and without running their code.

A pickle can call any importable function while it loads (`os.system`, `subprocess.Popen`, ...), so a
file from elsewhere must never reach `pickle.load`. `load_demo` uses a restricted unpickler whose
`find_class` knows a short allowlist:

- the demo classes (`Demo`, `Observation`, the observation/camera configs and noise models VLMbench's
  data loader adds when it rewrites a pickle, PyRep's `RenderMode`) under
  both VLMbench's module names (`amsolver.*`) and RLBench's (`rlbench.*`), mapped to inert stand-ins
  defined here: they only store the attributes the pickle gives them;
- the numpy helpers that rebuild arrays, dtypes and scalars (`numpy._core.*` and the numpy 1.x
  `numpy.core.*` spellings), which only construct data;
- a few data-only builtins (set, frozenset, bytearray, complex, OrderedDict, `_codecs.encode` for
  protocol-2 bytes) and a safe `copyreg._reconstructor` (protocol 0/1 objects) limited to stand-ins.

Any other global is refused with `UnsafePickleError` (a `DataError`: the episode is skipped and listed).

What the allowlist may still be asked to do is bounded too (`vlcdata.core.limits`), each breach a DataError:

- size: a file over `pickle_bytes` is refused before it is read;
- allocation: every allowlisted function is reached through `_Guarded`, which checks its arguments first
  (an array or bytearray over `pickle_array_bytes`, such as the 30-byte `bytearray(10**9)`, is refused
  before it exists); arrays are rebuilt as `_PickledArray`, whose `__setstate__` checks the declared shape,
  dtype and data length before numpy sees them (object arrays are refused: a short list segfaults numpy);
- attribute writes: pickle's BUILD sets attributes on whatever object is on its stack. Guarded functions
  and stand-in classes refuse it, so a pickle cannot rewrite `__defaults__` (or anything else) on an
  allowlisted function or class;
- dtypes: `numpy.dtype` builds a `_DtypeSpec` that only records its description (type code, byte order,
  fields, subarray); numpy's own dtype `__setstate__` trusts its state, and a forged one (an object field
  with flags 0, a field at offset 2^40) makes the next copy of the array segfault. Each dtype is rebuilt
  from the description through numpy's public constructor, which checks it, with object fields refused;
- loading: the unpickler counts every object it pushes while it runs and stops past `pickle_nodes`, so a
  60 MB pickle of 30M references to one list is refused after the first million, not after 2.6 GB;
- shape: the loaded object is walked once, iteratively; more than `pickle_nodes` objects (shared ones
  counted each time they are reached: a 644-byte "billion laughs" of nested lists is 10^9 of them) or
  nesting deeper than `pickle_depth` is refused, so nothing downstream (repr, hashing, JSON) can explode
  or recurse too deep.
"""

from __future__ import annotations

import codecs
import collections
import functools
import importlib
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from vlcdata.core import limits
from vlcdata.core.errors import DataError


class UnsafePickleError(DataError):
    """The pickle references a global outside the allowlist; nothing it names was called."""


class _ClosedClass(type):
    """Stand-in classes cannot be changed after definition (a pickle's BUILD would otherwise set class
    attributes such as properties or `__setstate__` for every later load in the process)."""

    def __setattr__(cls, name: str, value: Any) -> None:
        raise UnsafePickleError(f"refused setting {name} on the stand-in class {cls.__name__}")

    def __delattr__(cls, name: str) -> None:
        raise UnsafePickleError(f"refused deleting {name} on the stand-in class {cls.__name__}")


class StandIn(metaclass=_ClosedClass):
    """A plain attribute bag standing in for a class we refuse to import.

    Accepts any constructor arguments (kept in `_args`) and any pickled state, and has no behaviour.
    """

    _stand_in_for = ""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if args or kwargs:
            self.__dict__["_args"] = args
            self.__dict__["_kwargs"] = kwargs

    def __setstate__(self, state: Any) -> None:
        slots = None
        if isinstance(state, tuple) and len(state) == 2 and (state[0] is None or isinstance(state[0], dict)):
            state, slots = state
        for part in (state, slots):
            if isinstance(part, dict):
                self.__dict__.update({str(k): v for k, v in part.items()})
            elif part is not None:
                self.__dict__["_state"] = part

    def __repr__(self) -> str:
        return f"<stand-in for {self._stand_in_for} with {sorted(self.__dict__)}>"


class Demo(StandIn):
    """Stand-in for `rlbench.demo.Demo` / `amsolver.demo.Demo`: `_observations`, `random_seed`, and
    (VLMbench) `high_level_instructions`."""

    _stand_in_for = "Demo"

    @property
    def observations(self) -> list[Any]:
        obs = self.__dict__.get("_observations")
        return list(obs) if isinstance(obs, (list, tuple)) else []

    def __len__(self) -> int:
        return len(self.observations)


class Observation(StandIn):
    """Stand-in for `rlbench.backend.observation.Observation` (and VLMbench's copy in `amsolver`)."""

    _stand_in_for = "Observation"


class ObservationConfig(StandIn):
    _stand_in_for = "ObservationConfig"


class CameraConfig(StandIn):
    _stand_in_for = "CameraConfig"


class NoiseModel(StandIn):
    """Stand-in for the configs' noise models (`Identity`, `GaussianNoise`)."""

    _stand_in_for = "NoiseModel"


class RenderMode(StandIn):
    """PyRep's RenderMode enum member, kept as its raw value in `_args`."""

    _stand_in_for = "RenderMode"


_STAND_INS: dict[str, type[StandIn]] = {
    "demo.Demo": Demo,
    "backend.observation.Observation": Observation,
    "observation_config.ObservationConfig": ObservationConfig,
    "observation_config.CameraConfig": CameraConfig,
    "noise_model.NoiseModel": NoiseModel,
    "noise_model.Identity": NoiseModel,
    "noise_model.GaussianNoise": NoiseModel,
}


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


class _DtypeSpec:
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


def _make_dtype_spec(obj: Any, *args: Any) -> _DtypeSpec:
    _check_dtype(obj, *args)
    return _DtypeSpec(obj)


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
    if not isinstance(spec, _DtypeSpec):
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


class _Guarded:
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


_NDARRAY_MARKER = _Guarded("numpy.ndarray", None)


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


def _safe_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """`copyreg._reconstructor` for protocol 0/1 pickles, limited to stand-in classes on `object`."""
    if not (isinstance(cls, type) and issubclass(cls, StandIn)) or base is not object:
        raise UnsafePickleError("refused copyreg._reconstructor on a class outside the stand-ins")
    return object.__new__(cls)


def _build_allowlist() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {}
    for prefix in ("rlbench", "amsolver"):
        for suffix, cls in _STAND_INS.items():
            mod, _, name = suffix.rpartition(".")
            allowed[(f"{prefix}.{mod}", name)] = cls
    allowed[("pyrep.const", "RenderMode")] = RenderMode
    multiarray = ("numpy._core.multiarray", "numpy.core.multiarray")
    numeric = ("numpy._core.numeric", "numpy.core.numeric")
    _numpy_attr(multiarray, "scalar"), _numpy_attr(numeric, "_frombuffer")  # this numpy has both
    scalar = _Guarded("numpy scalar", _scalar)
    frombuffer = _Guarded("numpy _frombuffer", _frombuffer)
    reconstruct = _Guarded("numpy _reconstruct", _reconstruct)
    for spelling in ("numpy._core", "numpy.core"):
        allowed[(f"{spelling}.multiarray", "_reconstruct")] = reconstruct
        allowed[(f"{spelling}.multiarray", "scalar")] = scalar
        allowed[(f"{spelling}.numeric", "_frombuffer")] = frombuffer
    allowed[("numpy", "ndarray")] = _NDARRAY_MARKER
    allowed[("numpy", "dtype")] = _Guarded("numpy.dtype", _make_dtype_spec)
    allowed[("builtins", "set")] = _Guarded("set", set, _check_iterable)
    allowed[("builtins", "frozenset")] = _Guarded("frozenset", frozenset, _check_iterable)
    allowed[("builtins", "bytearray")] = _Guarded("bytearray", bytearray, _check_bytearray)
    allowed[("builtins", "complex")] = _Guarded("complex", complex, _check_complex)
    allowed[("builtins", "object")] = object  # only ever a marker argument of _reconstructor
    allowed[("collections", "OrderedDict")] = _Guarded("OrderedDict", collections.OrderedDict, _check_ordered_dict)
    allowed[("_codecs", "encode")] = _Guarded("_codecs.encode", codecs.encode, _check_encode)
    allowed[("copyreg", "_reconstructor")] = _Guarded("copyreg._reconstructor", _safe_reconstructor)
    # protocol 0-2 pickles spell builtins and copyreg the Python 2 way
    for (mod, name), obj in list(allowed.items()):
        py2 = {"builtins": "__builtin__", "copyreg": "copy_reg"}.get(mod)
        if py2:
            allowed[(py2, name)] = obj
    return allowed


_ALLOWED = _build_allowlist()
_LEAVES = (str, bytes, bytearray, int, float, complex, bool, type(None), np.ndarray, np.generic, np.dtype,
           _DtypeSpec)


def check_shape(obj: Any) -> None:
    """UnsafePickleError when the loaded object has more than `pickle_nodes` nodes counted as a tree (shared
    objects once per reference) or nests deeper than `pickle_depth`. Iterative, linear in distinct objects:
    each container's subtree size and height are computed once and reused wherever it is shared."""
    lim = limits.current()
    size: dict[int, int] = {}
    height: dict[int, int] = {}
    on_path: set[int] = set()
    keep: list[Any] = []  # ids stay valid while we hold the objects
    stack: list[tuple[Any, bool]] = [(obj, False)]
    while stack:
        node, expanded = stack.pop()
        nid = id(node)
        if expanded:
            kids = [k for k in _children(node) if not isinstance(k, _LEAVES)]
            size[nid] = min(1 + sum(size.get(id(k), 1) for k in kids) + _leaf_count(node), lim.pickle_nodes + 1)
            height[nid] = 1 + max((height.get(id(k), 0) for k in kids), default=0)
            on_path.discard(nid)
            if size[nid] > lim.pickle_nodes:
                raise UnsafePickleError(f"refused a pickle of more than {lim.pickle_nodes} objects "
                                        "(limit pickle_nodes; shared objects count once per reference)")
            if height[nid] > lim.pickle_depth:
                raise UnsafePickleError(f"refused a pickle nested deeper than {lim.pickle_depth} levels "
                                        "(limit pickle_depth)")
            continue
        if nid in size or nid in on_path:  # done already (shared), or a cycle back to an ancestor
            continue
        on_path.add(nid)
        keep.append(node)
        stack.append((node, True))
        if len(on_path) > lim.pickle_depth:
            raise UnsafePickleError(f"refused a pickle nested deeper than {lim.pickle_depth} levels "
                                    "(limit pickle_depth)")
        pushed: set[int] = set()  # each distinct child once: 4M references to one list are one entry, not 4M
        for k in _children(node):
            if not isinstance(k, _LEAVES) and id(k) not in size and id(k) not in pushed:
                pushed.add(id(k))
                stack.append((k, False))


def _children(node: Any) -> list[Any]:
    if isinstance(node, dict):
        return [*node.keys(), *node.values()]
    if isinstance(node, (list, tuple, set, frozenset)):
        return list(node)
    if isinstance(node, StandIn):
        return list(node.__dict__.values())
    return []


def _leaf_count(node: Any) -> int:
    return sum(1 for k in _children(node) if isinstance(k, _LEAVES))


# opcodes that push no new object (framing, marks, memo writes, and filling containers already counted)
_NO_PUSH = {"PROTO", "FRAME", "STOP", "POP", "POP_MARK", "MARK", "PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE",
            "APPEND", "APPENDS", "SETITEM", "SETITEMS", "ADDITEMS", "BUILD"}


def _counting(op: Any) -> Any:
    def run(self: RestrictedUnpickler) -> None:
        self.pushed += 1
        if self.pushed > self.max_pushed:
            raise UnsafePickleError(f"refused a pickle of more than {self.max_pushed} objects while loading "
                                    "(limit pickle_nodes; shared objects count once per reference)")
        op(self)
    return run


def _counting_dispatch() -> dict[int, Any]:
    import pickletools

    no_push = {op.code.encode("latin1")[0] for op in pickletools.opcodes if op.name in _NO_PUSH}
    return {code: fn if code in no_push else _counting(fn) for code, fn in pickle._Unpickler.dispatch.items()}


class _Allowlist:
    """find_class / persistent_load of both unpicklers."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refused global {module}.{name}: low_dim_obs.pkl may only hold RLBench/VLMbench demo "
                "classes and numpy arrays"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refused persistent id in pickle")


class RestrictedUnpickler(_Allowlist, pickle._Unpickler):
    """Unpickler that resolves only allowlisted globals (see module docstring). It is pickle's Python
    implementation, so every pushed object is counted as it is made."""

    dispatch = _counting_dispatch()

    def __init__(self, file: Any) -> None:
        super().__init__(file)
        self.pushed = 0
        self.max_pushed = limits.current().pickle_nodes


C_PATH_FACTOR = 1  # pickles up to this many times pickle_nodes bytes are loaded by the C unpickler


class _SmallUnpickler(_Allowlist, pickle.Unpickler):
    """The C unpickler with the same allowlist, for a pickle of at most C_PATH_FACTOR x `pickle_nodes` bytes:
    every opcode takes at least one byte and pushes at most one object, so it cannot push more than the limit
    and counting as it loads would only cost time (the Python unpickler is ~2.5x slower on a 3 MB demo).
    Measured: at 4x (4M pushes) the shape walk then took 16 s on a loaded core to refuse 2M references,
    against 3.5 s for the counting loader, so the C path stays within the limit itself."""


def loads_restricted(data: bytes) -> Any:
    """Unpickle bytes with the allowlist and the limits; any failure is a DataError."""
    try:
        small = len(data) <= C_PATH_FACTOR * limits.current().pickle_nodes
        obj = (_SmallUnpickler if small else RestrictedUnpickler)(io.BytesIO(data)).load()
        check_shape(obj)
        return obj
    except DataError:
        raise
    except RecursionError:
        raise DataError("unreadable pickle (nested too deeply)") from None
    except Exception as exc:  # corrupt pickles raise many types (EOFError, UnpicklingError, TypeError, ...)
        raise DataError(f"unreadable pickle ({type(exc).__name__}: {exc})") from None


def load_demo(path: Path) -> Demo:
    """The `Demo` stand-in stored in an RLBench/VLMbench `low_dim_obs.pkl` (DataError if it is not one)."""
    path = Path(path)
    cap = limits.current().pickle_bytes
    try:
        size = path.stat().st_size
        if size > cap:
            raise DataError(f"{path.name} is {size} bytes, over the limit pickle_bytes={cap}")
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read {path.name} ({exc.strerror})") from None
    obj = loads_restricted(data)
    if not isinstance(obj, Demo):
        raise DataError(f"{path.name} holds {type(obj).__name__}, not an RLBench Demo")
    return obj
