"""Inert stand-ins for the RLBench/VLMbench classes a `low_dim_obs.pkl` names: they only store the attributes the
pickle gives them, and refuse every other write (`vlcdata.sources.vlmbench.safe_pickle` maps the classes here)."""

from __future__ import annotations

from typing import Any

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


STAND_INS: dict[str, type[StandIn]] = {
    "demo.Demo": Demo,
    "backend.observation.Observation": Observation,
    "observation_config.ObservationConfig": ObservationConfig,
    "observation_config.CameraConfig": CameraConfig,
    "noise_model.NoiseModel": NoiseModel,
    "noise_model.Identity": NoiseModel,
    "noise_model.GaussianNoise": NoiseModel,
}
