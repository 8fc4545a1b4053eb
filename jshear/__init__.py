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

from jshear._version import __version__  # noqa: E402
from jshear import compilation as _compilation  # noqa: E402
from jshear.compilation import enable_compilation_cache  # noqa: E402

# JSHEAR_COMPILATION_CACHE=<folder>: the user's opt-in to jax's persistent cache.
_compilation.cache_from_env()
from jshear import devices as _devices  # noqa: E402

# JSHEAR_CPU_DEVICES=N|auto: one process runs a sweep on N CPU devices (jshear.devices).
_devices.from_env()
from jshear.devices import use_cpu_devices  # noqa: E402
from jshear import models, observables, status  # noqa: E402
from jshear.sweeps import sweep  # noqa: E402
from jshear.io import load, merge  # noqa: E402
from jshear.plan import plan  # noqa: E402
from jshear.program import Program  # noqa: E402
from jshear.result import Result  # noqa: E402
from jshear.status import SimulationError  # noqa: E402
from jshear.stopping import SweepStopped  # noqa: E402
from jshear.commits import WriteError  # noqa: E402
from jshear.io import SweepLocked  # noqa: E402
from jshear._x64 import scope as x64  # noqa: E402

__all__ = ["sweep", "plan", "load", "merge", "use_cpu_devices", "enable_compilation_cache",
           "x64", "Result", "Program", "SimulationError", "SweepStopped", "WriteError", "SweepLocked",
           "models", "observables", "status", "__version__"]


def __getattr__(name):
    # `jshear.meso`, `jshear.dem`, `jshear.lammps` without importing them up front.
    if name in ("meso", "dem", "lammps"):
        import importlib
        return importlib.import_module(f"jshear.{name}")
    raise AttributeError(f"module 'jshear' has no attribute {name!r}")
