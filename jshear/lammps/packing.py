"""A prepared packing, what both sides of the LAMMPS comparison start from: one seed's
state from a sweep file's /packings (or any `DemState`) with its `DemParams`."""

from __future__ import annotations

import dataclasses as _dc
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jshear import _x64
from jshear import io as jio
from jshear.dem import packings as jpackings
from jshear.dem.config import DemParams
from jshear.dem.scene import scene_fn


class Packing(NamedTuple):
    """One prepared packing: what the LAMMPS scene is made of.

    Attributes:
      state: `DemState` of one system (no batch axis; numpy or jax leaves).
      params: `DemParams` it was prepared with (dt, dtype, skin may differ).
      seed: its seed (None if not from a sweep file).
    """

    state: object
    params: DemParams
    seed: int | None = None


@_x64.scoped
def read_packing(path, seed: int | None = None, **overrides) -> Packing:
    """The prepared packing of one seed from a sweep file's /packings.

    Args:
      path: a DEM sweep file (its preparation ran).
      seed: which seed (default: the first the file holds).
      overrides: DemParams fields to change (e.g. dt, max_neighbors); the packing's own
        parameters (`packing=True` fields) are taken from the file.

    Returns:
      Packing, its state's leaves numpy arrays.
    """
    saved, seeds, meta = jio.read_packings(path)
    if seed is None:
        seed = seeds[0]
    if seed not in seeds:
        raise ValueError(f"{os.fspath(path)!r} has no packing for seed {seed}; it holds "
                         f"seeds {seeds}")
    names = {f.name for f in _dc.fields(DemParams)}
    kw = {k: v for k, v in meta.items() if k in names}
    for key in ("dt", "dtype", "skin"):
        if f"prepared_{key}" in meta:
            kw[key] = meta[f"prepared_{key}"]
    kw.update(overrides)
    params = DemParams(**kw)
    cfg = params.system()
    template = jax.eval_shape(jax.vmap(scene_fn(params.scene(), cfg)),
                              jax.ShapeDtypeStruct((1, 2), jnp.uint32))
    states = jpackings.read(cfg, path, template, [seed])
    state = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), states)
    return Packing(state, params, int(seed))
