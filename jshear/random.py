"""A counter-based generator for the hot loops: Philox4x32-10.

The mesoscopic model draws L fresh numbers per lattice per step; with jax's default
threefry generator that drawing takes two thirds of the step on a CPU. Philox4x32-10
(Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as easy as 1, 2, 3", SC 2011),
written here from the paper's definition, needs 10 rounds of two 32x32->64 multiplies per
four 32-bit outputs, which XLA vectorises well. It is counter-based like threefry: the
numbers are a pure function of (key, counter), so results are reproducible and
independent of batching. Tested against the Random123 known-answer vectors.

The multiplies are uint64, which needs jax's 64-bit mode: jshear's sweeps run inside it
(`jshear._x64`); a call outside it is refused rather than truncated to wrong numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_M0, _M1 = 0xD2511F53, 0xCD9E8D57
_W0, _W1 = 0x9E3779B9, 0xBB67AE85


def philox4x32(counter, key, rounds: int = 10):
    """Philox4x32 block function.

    Args:
      counter: tuple of four uint32 arrays (broadcastable).
      key: tuple of two uint32 arrays.

    Returns:
      tuple of four uint32 arrays.
    """
    if not jax.config.jax_enable_x64:
        raise RuntimeError("jshear.random.philox4x32 needs jax's 64-bit mode for its "
                           "32x32->64 multiplies: call it inside jshear.x64() "
                           "(jshear.sweep does)")
    u32, u64 = jnp.uint32, jnp.uint64
    c0, c1, c2, c3 = (jnp.asarray(c, u32) for c in counter)
    k0, k1 = (jnp.asarray(k, u32) for k in key)
    for _ in range(rounds):
        p0 = c0.astype(u64) * u64(_M0)
        p1 = c2.astype(u64) * u64(_M1)
        c0, c1, c2, c3 = ((p1 >> 32).astype(u32) ^ c1 ^ k0, p1.astype(u32),
                          (p0 >> 32).astype(u32) ^ c3 ^ k1, p0.astype(u32))
        k0, k1 = k0 + u32(_W0), k1 + u32(_W1)
    return c0, c1, c2, c3


def _bits_to_unit(bits, dtype):
    """uint32 words -> floats uniform in [0, 1) (float64 uses two words per number)."""
    if jnp.dtype(dtype) == jnp.float32:
        mantissa = (bits >> 9) | jnp.uint32(0x3F800000)
        return jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0
    hi, lo = bits[0::2].astype(jnp.uint64), bits[1::2].astype(jnp.uint64)
    word = (hi << 20) ^ (lo >> 12) | jnp.uint64(0x3FF0000000000000)
    return jax.lax.bitcast_convert_type(word, jnp.float64) - 1.0


def uniform(key, counter, n: int, dtype=jnp.float32, stream: int = 0):
    """`n` numbers uniform in [0, 1) for (key, counter, stream).

    Args:
      key: uint32 `[2]` (a raw jax PRNGKey).
      counter: uint32 scalar, e.g. the step number; each value gives fresh numbers.
      n: how many numbers (static).
      dtype: float32 (one 32-bit word per number) or float64 (two).
      stream: static int separating independent uses of the same key and counter.

    Returns:
      `[n]` array of dtype.
    """
    words = n if jnp.dtype(dtype) == jnp.float32 else 2 * n
    blocks = -(-words // 4)
    idx = jnp.arange(blocks, dtype=jnp.uint32)
    zero = jnp.zeros_like(idx)
    out = philox4x32((idx, zero + jnp.asarray(counter, jnp.uint32), zero + jnp.uint32(stream), zero),
                     (key[0], key[1]))
    bits = jnp.stack(out, axis=-1).reshape(-1)[:words]
    return _bits_to_unit(bits, dtype)
