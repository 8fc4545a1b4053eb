"""`jshear.x64()`, the one documented way to run jshear's lower-level functions in
float64, on every supported jax (.ci/run also runs this module on jax 0.6.1, the oldest)."""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jshear
from jshear import random as jrandom


def test_x64_scopes_float64_and_ends_with_the_block():
    before = jax.config.jax_enable_x64
    with jshear.x64():
        assert jnp.zeros(2, jnp.float64).dtype == jnp.float64
        with jshear.x64(False):
            assert jnp.asarray(1.0).dtype == jnp.float32
        assert jnp.asarray(1.0).dtype == jnp.float64
    assert jax.config.jax_enable_x64 == before


def test_x64_is_this_threads_only():
    seen = {}
    with jshear.x64():
        thread = threading.Thread(target=lambda: seen.update(
            dtype=jnp.asarray(1.0).dtype))
        thread.start()
        thread.join()
    assert seen["dtype"] == jnp.dtype("float32") or jax.config.jax_enable_x64


def test_a_lower_level_function_refused_outside_runs_inside():
    counter = tuple(np.uint32([k]) for k in range(4))
    key = (np.uint32([7]), np.uint32([9]))
    if not jax.config.jax_enable_x64:
        try:
            jrandom.philox4x32(counter, key)
        except RuntimeError as err:
            assert "jshear.x64()" in str(err)
        else:
            raise AssertionError("philox4x32 ran outside 64-bit mode")
    with jshear.x64():
        out = jrandom.philox4x32(counter, key)
    assert all(np.asarray(o).dtype == np.uint32 for o in out)
    # Random123's known-answer test of Philox4x32-10: counter 0, key 0.
    with jshear.x64():
        zero = jrandom.philox4x32(tuple(np.uint32([0]) for _ in range(4)),
                                  (np.uint32([0]), np.uint32([0])))
    assert [int(np.asarray(o)[0]) for o in zero] == [0x6627E8D5, 0xE169C58D, 0xBC57AC4C,
                                                     0x9B00DBD8]


def test_x64_refuses_what_is_not_a_bool():
    with pytest.raises(ValueError, match="enabled must be True or False, got 'yes'"):
        jshear.x64("yes")
