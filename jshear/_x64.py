"""jax's 64-bit mode, scoped to jshear's own calls.

The DEM runs in float64, which jax allows only in its 64-bit mode (`jax_enable_x64`).
That mode is jax's global state, shared with the user's own jax code, so jshear never
turns it on for the process: every public entry point that traces or runs jax code
(`jshear.sweep`, `jshear.dem.free_grains` and the functions it returns, the LAMMPS
bridge) runs inside `scope()`, a thread-local setting that ends with the call. Arrays a
call returns keep their dtypes (numpy arrays, or jax arrays made inside the scope).

Code of the user's that calls jshear's lower-level functions (a `Program`'s functions,
`jshear.dem.step`) in float64 wraps them in `jshear.x64()` or jax's own
`jax.enable_x64(True)`.
"""

from __future__ import annotations

import functools
from typing import Callable, TypeVar

import jax

F = TypeVar("F", bound=Callable)


def scope():
    """A context manager under which jax runs in 64-bit mode (this thread only)."""
    enable = getattr(jax, "enable_x64", None)
    if enable is None:  # jax before the public context manager
        from jax.experimental import enable_x64 as enable
    return enable(True)


def scoped(fn: F) -> F:
    """`fn` run inside `scope()`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with scope():
            return fn(*args, **kwargs)
    return wrapper  # type: ignore[return-value]
