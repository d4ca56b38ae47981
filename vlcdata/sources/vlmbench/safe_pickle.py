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
"""

from __future__ import annotations

import codecs
import collections
import importlib
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from vlcdata.core.errors import DataError

MAX_PICKLE_BYTES = 512 << 20  # low_dim_obs.pkl files are a few MB; refuse absurd ones before reading


class UnsafePickleError(DataError):
    """The pickle references a global outside the allowlist; nothing it names was called."""


class StandIn:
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
    for spelling in ("numpy._core", "numpy.core"):
        allowed[(f"{spelling}.multiarray", "_reconstruct")] = _numpy_attr(multiarray, "_reconstruct")
        allowed[(f"{spelling}.multiarray", "scalar")] = _numpy_attr(multiarray, "scalar")
        allowed[(f"{spelling}.numeric", "_frombuffer")] = _numpy_attr(numeric, "_frombuffer")
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    allowed[("builtins", "set")] = set
    allowed[("builtins", "frozenset")] = frozenset
    allowed[("builtins", "bytearray")] = bytearray
    allowed[("builtins", "complex")] = complex
    allowed[("builtins", "object")] = object  # only ever a marker argument of _reconstructor
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    allowed[("_codecs", "encode")] = codecs.encode
    allowed[("copyreg", "_reconstructor")] = _safe_reconstructor
    # protocol 0-2 pickles spell builtins and copyreg the Python 2 way
    for (mod, name), obj in list(allowed.items()):
        py2 = {"builtins": "__builtin__", "copyreg": "copy_reg"}.get(mod)
        if py2:
            allowed[(py2, name)] = obj
    return allowed


_ALLOWED = _build_allowlist()


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allowlisted globals (see module docstring)."""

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


def loads_restricted(data: bytes) -> Any:
    """Unpickle bytes with the allowlist; any failure is a DataError."""
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except DataError:
        raise
    except RecursionError:
        raise DataError("unreadable pickle (nested too deeply)") from None
    except Exception as exc:  # corrupt pickles raise many types (EOFError, UnpicklingError, TypeError, ...)
        raise DataError(f"unreadable pickle ({type(exc).__name__}: {exc})") from None


def load_demo(path: Path) -> Demo:
    """The `Demo` stand-in stored in an RLBench/VLMbench `low_dim_obs.pkl` (DataError if it is not one)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_PICKLE_BYTES:
            raise DataError(f"{path.name} is {size} bytes; refusing pickles over {MAX_PICKLE_BYTES} bytes")
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read {path.name} ({exc.strerror})") from None
    obj = loads_restricted(data)
    if not isinstance(obj, Demo):
        raise DataError(f"{path.name} holds {type(obj).__name__}, not an RLBench Demo")
    return obj
