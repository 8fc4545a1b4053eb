"""The neighbour-list rebuild as compiled C++ (csrc/dem_rebuild.cc), called through XLA's
FFI on the CPU: what `jshear.dem.pairs.jax_rebuild` does, with the same integers (jax-md's
candidate list, the rows, the pair list, the overflow flags) and the same bits (the
effective masses, the history moved to the new pairs).

Why: XLA's CPU code for jax-md's Dense cell-list update (every particle against the 9 x
cell-capacity slots of its neighbouring cells, 144 here, with a non-vectorised `mod` per
component and a size-2 reduction per candidate) is most of the JAX rebuild's cost; the
handler visits only the occupied slots (benchmarks/RESULTS.md, "The neighbour-list
rebuild").

It runs where the contact step takes the compiled kernel (`kernel.uses_compiled`), the
handler is found and the list's geometry is one it serves (`supports`: a cell list of at
least 3 cells a side); elsewhere, and under differentiation (a custom JVP), the JAX
rebuild runs; and where the system's `SystemConfig.compiled_rebuild` is False (for
comparisons: `jshear.dem.program(_compiled_rebuild=False)`; part of the static
configuration, and so of every compiled program's key). The handler lives in the contact kernel's shared object
(`kernel.library_path()`: $JSHEAR_KERNEL_LIB names another build of it). Under `jax.vmap` the call gets every input with
the batch in front ("broadcast_all") and loops over the members in C++.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import util as jmd_util

from jshear.dem import kernel
from jshear.dem.config import SystemConfig

TARGET = "jshear_dem_rebuild"
_SYMBOL = "JshearDemRebuild"
_HANDLER = kernel.Companion(TARGET, _SYMBOL, "csrc/dem_rebuild.cc")


def available() -> bool:
    """Whether the compiled rebuild loaded and is registered with XLA (CPU only)."""
    return _HANDLER.available()


def unavailable_reason() -> str | None:
    """Why `available()` is False (None where it is True)."""
    return _HANDLER.unavailable_reason()


class Grid(NamedTuple):
    """jax-md's numbers of a candidate list: cutoff_sq its cutoff squared, cells `[2]` its
    cell list's cells per side, cell_size `[2]` their size (a numpy array in the dtype
    jax-md makes it in: float32, from its float32 copy of the box)."""

    cutoff_sq: float
    cells: tuple
    cell_size: np.ndarray


def grid_of(box, cutoff) -> Grid:
    """The `Grid` of `partition.neighbor_list(displacement, box, cutoff)`, made as jax-md
    makes it (in jax's precision of the moment: call it where the list's functions are
    made): the cutoff through `lax.stop_gradient`, squared; the cell list's
    `_cell_dimensions` of the box cast to float32 (jax-md's `box = f32(box)`), in numpy."""
    with jax.ensure_compile_time_eval():  # concrete, also where a step is being traced
        c = jax.lax.stop_gradient(cutoff) + jax.lax.stop_gradient(0.0)
        cutoff_sq = float(c ** 2)
        box_f32 = jmd_util.f32(jax.lax.stop_gradient(box))
    min_cell = np.array(c) if jmd_util.is_array(c) else c
    box_size = np.reshape(np.array(box_f32), (1, -1))
    cells = np.floor(box_size / min_cell)
    size = box_size / cells
    return Grid(cutoff_sq, tuple(int(k) for k in cells.reshape(-1)), size.reshape(-1))


def supports(candidates, grid: Grid) -> bool:
    """Whether the handler serves a jax-md candidate list (static facts only): a Dense
    list on a cell list of at least 3 cells a side (jax-md makes one where a cell of the
    cutoff fits 3 times) whose rows are shorter than the cells' 9 x capacity slots."""
    capacity = candidates.cell_list_capacity
    if candidates.cell_list_fn is None or capacity is None:
        return False
    return min(grid.cells) >= 3 and candidates.max_occupancy < 9 * capacity


def uses_compiled(cfg: SystemConfig, candidates, grid: Grid) -> bool:
    """Whether a system's rebuild takes the compiled path (decided when it is traced): the
    contact step's path (`cfg.contact_kernel`) is the compiled one, `cfg.compiled_rebuild`,
    the handler is available and serves the list."""
    return (cfg.compiled_rebuild and kernel.uses_compiled(cfg.contact_kernel) and available()
            and supports(candidates, grid))


def rebuild_lists(pos, radius, mass, old_partner, old_xi, old_error, *, box, grid: Grid,
                  cell_capacity: int, max_occupancy: int, wall_radius: float, skin: float,
                  width: int, n_pairs: int):
    """One member's rebuild (vmap it for a batch), as `jshear.dem.pairs.jax_rebuild`.

    Args:
      pos: `[n_total, 2]` bulk grains, then the bottom and top walls' grains.
      radius, mass: `[n]` bulk grains. wall_radius: the wall grains' radius (static).
      old_partner: `[W_old, n]` int32 rows being replaced; old_xi `[n_xi, P_old]` their
        pairs' history (n_xi 2, or 0 without friction; P_old =
        `pairs.pair_capacity(W_old, n)`); old_error: uint8 jax-md error code of the
        candidate list being replaced.
      box: `[2]` (lx, box_z) in the dtype. grid: the candidate list's `Grid`;
        cell_capacity, max_occupancy: its capacities (static). skin: the rows' skin.
      width: W, slots of the new rows; n_pairs: P = `pairs.pair_capacity(W, n)`.

    Returns:
      (idx `[n_total, max_occupancy]` int32 jax-md's candidates, error uint8 (the old
      code and this list's overflow bits), partner `[W, n]` int32, pair_slot `[P]`,
      slot_pair `[W, n]`, pair_i, pair_j `[P]` int32, pair_meff `[P]`, xi `[n_xi, P]`,
      flags int32: 1 a row holds more than W, 2 the pair list does not fit).
    """
    if not available():
        raise RuntimeError(f"jshear compiled rebuild unavailable: {unavailable_reason()}")
    dtype = jnp.result_type(pos)
    if dtype not in (jnp.float32, jnp.float64):
        raise TypeError(f"float32 or float64 only, got {dtype}")
    nt, n = pos.shape[-2], radius.shape[-1]
    n_xi = old_xi.shape[-2]
    i32 = jnp.int32
    out_types = (jax.ShapeDtypeStruct((nt, max_occupancy), i32),
                 jax.ShapeDtypeStruct((), jnp.uint8),
                 jax.ShapeDtypeStruct((width, n), i32),
                 jax.ShapeDtypeStruct((n_pairs,), i32),
                 jax.ShapeDtypeStruct((width, n), i32),
                 jax.ShapeDtypeStruct((n_pairs,), i32),
                 jax.ShapeDtypeStruct((n_pairs,), i32),
                 jax.ShapeDtypeStruct((n_pairs,), dtype),
                 jax.ShapeDtypeStruct((n_xi, n_pairs), dtype),
                 jax.ShapeDtypeStruct((), i32))
    call = jax.ffi.ffi_call(TARGET, out_types, vmap_method="broadcast_all")
    f64 = np.float64
    box = np.asarray(box)
    return call(jnp.asarray(pos, dtype), cell_hash(pos, grid), jnp.asarray(radius, dtype),
                jnp.asarray(mass, dtype), jnp.asarray(old_partner, i32),
                jnp.asarray(old_xi, dtype), jnp.asarray(old_error, jnp.uint8),
                lx=f64(box[0]), lz=f64(box[1]), wall_radius=f64(wall_radius), skin=f64(skin),
                cutoff_sq=f64(grid.cutoff_sq), cells_x=np.int64(grid.cells[0]),
                cells_z=np.int64(grid.cells[1]), capacity=np.int64(cell_capacity))


def cell_hash(pos, grid: Grid):
    """`[n_total]` int32 each particle's cell ix + iz cells_x, by jax-md's expression
    (jax_md.partition.cell_list): made by XLA, which divides by the constant cell size as
    a product with its reciprocal, as in jax-md's own list."""
    cells = np.asarray(grid.cells, np.int32).reshape(1, -1)
    indices = jnp.array(pos / grid.cell_size.reshape(1, -1), dtype=jnp.int32)
    indices = jnp.mod(indices, cells)
    return jnp.sum(indices * np.array([1, grid.cells[0]], np.int32), axis=1).astype(jnp.int32)
