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
- allocation: every allowlisted function is reached through `Guarded` (`guarded.py`), which checks its arguments first
  (an array or bytearray over `pickle_array_bytes`, such as the 30-byte `bytearray(10**9)`, is refused
  before it exists); arrays are rebuilt as `_PickledArray`, whose `__setstate__` checks the declared shape,
  dtype and data length before numpy sees them (object arrays are refused: a short list segfaults numpy);
- attribute writes: pickle's BUILD sets attributes on whatever object is on its stack. Guarded functions
  and stand-in classes refuse it, so a pickle cannot rewrite `__defaults__` (or anything else) on an
  allowlisted function or class;
- dtypes: `numpy.dtype` builds a `DtypeSpec` that only records its description (type code, byte order,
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

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from vlcdata.core import limits
from vlcdata.core.errors import DataError
from vlcdata.sources.vlmbench.guarded import DtypeSpec, Guarded, data_globals
from vlcdata.sources.vlmbench.stand_ins import STAND_INS, Demo, RenderMode, StandIn, UnsafePickleError

__all__ = ["Demo", "UnsafePickleError", "check_shape", "load_demo", "loads_restricted"]


def _safe_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """`copyreg._reconstructor` for protocol 0/1 pickles, limited to stand-in classes on `object`."""
    if not (isinstance(cls, type) and issubclass(cls, StandIn)) or base is not object:
        raise UnsafePickleError("refused copyreg._reconstructor on a class outside the stand-ins")
    return object.__new__(cls)


def _build_allowlist() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {}
    for prefix in ("rlbench", "amsolver"):
        for suffix, cls in STAND_INS.items():
            mod, _, name = suffix.rpartition(".")
            allowed[(f"{prefix}.{mod}", name)] = cls
    allowed[("pyrep.const", "RenderMode")] = RenderMode
    allowed.update(data_globals())
    allowed[("copyreg", "_reconstructor")] = Guarded("copyreg._reconstructor", _safe_reconstructor)
    # protocol 0-2 pickles spell builtins and copyreg the Python 2 way
    for (mod, name), obj in list(allowed.items()):
        py2 = {"builtins": "__builtin__", "copyreg": "copy_reg"}.get(mod)
        if py2:
            allowed[(py2, name)] = obj
    return allowed


_ALLOWED = _build_allowlist()
_LEAVES = (str, bytes, bytearray, int, float, complex, bool, type(None), np.ndarray, np.generic, np.dtype,
           DtypeSpec)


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
