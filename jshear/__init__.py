"""jshear: granular shear in JAX.

2D DEM plane shear between rough walls and a 1D mesoscopic lattice model of shear
bands, batched over seeds and parameters, jit-compiled. Start with `jshear.sweep`.

Importing jshear turns on jax's 64-bit mode (`jax_enable_x64`) so that float64 runs are
available; every jshear array has an explicit dtype (float32 by default).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from jshear import driver, meso, observables, status  # noqa: E402
from jshear.io import load  # noqa: E402
from jshear.result import Result  # noqa: E402
from jshear.status import SimulationError  # noqa: E402
from jshear.driver import Program, sweep  # noqa: E402
from jshear.plan import plan  # noqa: E402

__all__ = ["sweep", "plan", "load", "Result", "Program", "SimulationError", "meso", "observables",
           "status", "driver", "__version__"]
