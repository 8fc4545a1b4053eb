"""jax's 64-bit mode, scoped to jshear's own calls.

The DEM runs in float64, which jax allows only in its 64-bit mode (`jax_enable_x64`).
That mode is jax's global state, shared with the user's own jax code, so jshear never
turns it on for the process: every public entry point that traces or runs jax code
(`jshear.sweep`, `jshear.dem.free_grains` and the functions it returns, the LAMMPS
bridge) runs inside `scope()`, a thread-local setting that ends with the call. Arrays a
call returns keep their dtypes (numpy arrays, or jax arrays made inside the scope).

Code of the user's that calls jshear's lower-level functions (a `Program`'s functions,
`jshear.dem.step`) in float64 wraps them in `jshear.x64()`, which works on every jax
the package supports (jax's own `jax.enable_x64` exists only from 0.8 on).
"""

from __future__ import annotations

import functools
from typing import Callable, TypeVar

import jax

F = TypeVar("F", bound=Callable)


def scope(enabled: bool = True):
    """A context manager under which jax runs in 64-bit mode (`enabled=False`: out of
    it), in this thread only, on every supported jax (0.6.1 on).

    Public as `jshear.x64`::

        with jshear.x64():
            state = step_fn(state)   # float64 arrays stay float64

    Args:
        enabled: True for 64-bit mode inside the block, False for jax's 32-bit default.

    Returns:
        A context manager. jax's own `jax.enable_x64` where it has one (jax >= 0.8),
        else `jax.experimental.enable_x64` / `disable_x64`.
    """
    from jshear._checks import check_bool
    enabled = check_bool("enabled", enabled)
    enable = getattr(jax, "enable_x64", None)
    if enable is not None:
        return enable(enabled)
    from jax import experimental  # jax before the public context manager
    return experimental.enable_x64() if enabled else experimental.disable_x64()


def scoped(fn: F) -> F:
    """`fn` run inside `scope()`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with scope():
            return fn(*args, **kwargs)
    return wrapper  # type: ignore[return-value]
