"""A restricted unpickler for RLBench's pickles: it never imports or runs anything else.

RLBench pickles `rlbench.demo.Demo` / `rlbench.backend.observation.Observation` objects that
reference numpy's array reconstruction. Every `rlbench.*` class becomes a plain stand-in that
only restores its `__dict__`; any other global is refused before it can be resolved.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from geomola.errors import InputError

_NUMPY_GLOBALS = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
}


class RefusedGlobal(pickle.UnpicklingError):
    """The pickle references a global outside the allowed set."""


class StandIn:
    """Plain object standing in for an RLBench class; it only keeps the pickled attributes."""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots-dict)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"unexpected state of type {type(state).__name__}")
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"<{type(self).__qualname__} stand-in with {sorted(self.__dict__)}>"


_STAND_INS: dict[tuple[str, str], type] = {}


class RestrictedUnpickler(pickle.Unpickler):
    """Resolves `rlbench.*` to stand-ins and numpy's reconstruction; refuses everything else."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "rlbench" or module.startswith("rlbench."):
            key = (module, name)
            if key not in _STAND_INS:
                _STAND_INS[key] = type(name, (StandIn,), {"__module__": f"geomola.standin.{module}"})
            return _STAND_INS[key]
        if (module, name) in _NUMPY_GLOBALS:
            return _NUMPY_GLOBALS[(module, name)]
        raise RefusedGlobal(f"refused global {module}.{name}: only rlbench.* classes and numpy arrays are allowed")


def load_restricted(path: Path) -> Any:
    """Unpickle `path` with the restricted unpickler; errors name the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file is missing")
    try:
        return RestrictedUnpickler(io.BytesIO(path.read_bytes())).load()
    except RefusedGlobal as exc:
        raise InputError(path, str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - truncated or corrupt pickles raise many types
        raise InputError(path, f"cannot be unpickled ({type(exc).__name__}: {exc})") from None
