"""The Philox4x32-10 generator: known-answer vectors and basic statistics."""

import jax
import numpy as np
import pytest

from jshear import _x64
from jshear import random as jrandom


@pytest.fixture(autouse=True)
def x64():
    # jshear's sweeps run the generator in jax's 64-bit mode (its uint64 multiplies).
    with _x64.scope():
        yield


def test_refused_outside_64_bit_mode():
    with _x64.scope(False), pytest.raises(RuntimeError, match="64-bit mode"):
        jrandom.philox4x32([np.uint32(0)] * 4, [np.uint32(0)] * 2)

# Random123's kat_vectors for philox4x32 with 10 rounds: (counter, key, expected).
KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]


@pytest.mark.parametrize("counter,key,expected", KAT)
def test_known_answers(counter, key, expected):
    out = jrandom.philox4x32([np.uint32(c) for c in counter], [np.uint32(k) for k in key])
    assert tuple(int(x) for x in out) == expected


@pytest.mark.heavy
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_uniform_statistics(dtype):
    key = jax.random.PRNGKey(7)
    draws = np.stack([np.asarray(jrandom.uniform(key, t, 1000, dtype)) for t in range(200)])
    assert draws.dtype == dtype and draws.shape == (200, 1000)
    assert draws.min() >= 0.0 and draws.max() < 1.0
    x = draws.ravel()
    # Kolmogorov-Smirnov distance against U(0, 1); 1.63 / sqrt(n) is the 1 % critical value.
    xs = np.sort(x)
    n = xs.size
    ks = np.max(np.maximum(np.arange(1, n + 1) / n - xs, xs - np.arange(n) / n))
    assert ks < 1.63 / np.sqrt(n)
    # Neighbours in a draw and the same site at successive counters are uncorrelated.
    for a, b in ((draws[:, :-1], draws[:, 1:]), (draws[:-1], draws[1:])):
        r = np.corrcoef(a.ravel(), b.ravel())[0, 1]
        assert abs(r) < 4 / np.sqrt(a.size)
    # Other keys and streams give other numbers.
    assert not np.array_equal(draws[0], np.asarray(jrandom.uniform(jax.random.PRNGKey(8), 0, 1000, dtype)))
    assert not np.array_equal(draws[0], np.asarray(jrandom.uniform(key, 0, 1000, dtype, stream=1)))
    if dtype == np.float64:  # finer than float32's 2**-24 grid
        assert np.any((x * 2**24) % 1 != 0)
