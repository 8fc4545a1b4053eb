"""jshear: granular shear in JAX.

2D DEM plane shear between rough walls and a 1D mesoscopic lattice model of shear
bands, batched over seeds and parameters, jit-compiled. Start with `jshear.sweep`.

Importing jshear changes none of jax's settings. The DEM runs in float64 (the meso model
in float32 by default): each call that runs a model turns on jax's 64-bit mode for its
own duration only, so the user's own jax code keeps jax's defaults; `jshear.x64()` is
that scope for the user's own calls of lower-level functions. The persistent
compilation cache is an opt-in (`enable_compilation_cache`, or the environment variable
JSHEAR_COMPILATION_CACHE); the `jshear` command line turns it on.

Two environment variables are read once, when jshear is imported, and nothing else is
applied at import: JSHEAR_COMPILATION_CACHE (a folder, or "off") and JSHEAR_CPU_DEVICES
("auto" or a count).
The models are found through `jshear.models` and imported when first used
(`jshear.dem`, `jshear.meso`).
"""

from jshear import _moved, models, observables, status
from jshear._version import __version__
from jshear._x64 import scope as x64
from jshear.io import SweepLocked, load, merge
from jshear.io.commits import WriteError
from jshear.plan import plan
from jshear.result import Result
from jshear.run import compilation as _compilation
from jshear.run import devices as _devices
from jshear.run.compilation import enable_compilation_cache
from jshear.run.devices import use_cpu_devices
from jshear.run.program import Program
from jshear.run.stopping import SweepStopped
from jshear.run.sweeps import sweep
from jshear.status import SimulationError

def _read_environment():
    """The environment's settings, read once at import (none of them creates a jax array
    or starts a backend, so the device count can still be set):
    JSHEAR_COMPILATION_CACHE=<folder>|off, the user's opt-in to jax's persistent cache;
    JSHEAR_CPU_DEVICES=N|auto, one process runs a sweep on N CPU devices
    (`jshear.run.devices`)."""
    _compilation.cache_from_env()
    _devices.from_env()


_read_environment()
_moved.install()

__all__ = ["sweep", "plan", "load", "merge", "use_cpu_devices", "enable_compilation_cache",
           "x64", "Result", "Program", "SimulationError", "SweepStopped", "WriteError", "SweepLocked",
           "models", "observables", "status", "__version__"]


def __getattr__(name):
    # `jshear.meso`, `jshear.dem`, `jshear.lammps` without importing them up front.
    if name in ("meso", "dem", "lammps", "run") or f"jshear.{name}" in _moved.MOVED:
        import importlib
        return importlib.import_module(f"jshear.{name}")
    raise AttributeError(f"module 'jshear' has no attribute {name!r}")
