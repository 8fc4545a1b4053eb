"""`Program`: what a model hands the sweep driver, and the helpers every model shares.

A model builds a Program for one sweep (`Model.build`); the driver (`jshear.run.driver`) runs
it chunk by chunk without knowing the physics. The functions of a Program work on the
whole batch of M members (member m = parameter m // S, seed m % S); a model written for
one system gets them from `batched_fns`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from jshear import status as jstatus
from jshear._checks import check_int
from jshear.run.compilation import cached, shapes_of


@dataclasses.dataclass(frozen=True)
class SweepOptions:
    """What every model's sweep shares, resolved by `jshear.run.options.resolve`.

    Attributes:
      seeds: the S seed numbers.
      base_seed: member keys are fold_in(PRNGKey(base_seed), seed number).
      n_blocks: time blocks (for block-averaged errors; chunks are whole blocks).
      chunk_blocks: blocks per chunk of work.
      member_group: members run together (vmapped) in a chunk; groups run one after
        another inside the same compiled chunk (`lax.map`). None: all at once. Not part
        of the sweep's identity: it changes the run time, not the physics.
      observables: the observables asked for (names).
      records: records kept as block sums (what the observables are made of).
      series: records also kept as full series.
      part: (K, N) when this sweep is the K-th of N parts of a larger one (`--part K/N`,
        merged by `jshear.merge`); sweep_seeds then the seeds of the whole sweep.
    """

    seeds: tuple
    base_seed: int
    n_blocks: int
    chunk_blocks: int
    member_group: int | None
    observables: tuple
    records: tuple
    series: tuple
    part: tuple | None = None
    sweep_seeds: tuple = ()

    def stored(self) -> dict:
        """The options as stored in a sweep file's config (member_group is not)."""
        return dict(n_blocks=self.n_blocks, chunk_blocks=self.chunk_blocks,
                    seed=self.base_seed, observables=list(self.observables),
                    records=list(self.records), series=list(self.series))


@dataclasses.dataclass(frozen=True)
class Hooks:
    """Optional model-specific hooks of a Program.

    Attributes:
      grow_fn: `carry -> carry` with more neighbour capacity; the driver calls it on a
        NEIGHBOR_OVERFLOW status and reruns the chunk (`until_fits`).
      frame_fn: `carry -> {name: [M, ...]}`, a snapshot of every member, saved after
        initialisation and after every chunk (`Result.frames`).
      packing_fn: `carry -> (pytree, meta)` after initialisation: the prepared initial
        states per seed and a JSON-able dict of what made them, kept in the file's
        /packings for reuse.
    """

    grow_fn: Callable | None = None
    frame_fn: Callable | None = None
    packing_fn: Callable | None = None


NO_HOOKS = Hooks()


@dataclasses.dataclass(frozen=True)
class Program:
    """What the sweep driver runs.

    Attributes:
      model: model name (its key in `jshear.models`).
      param_name: name of the sweep axis ("delta", "vw"); param_values its `[P]` values.
      options: the shared `SweepOptions` (seeds, blocks, grouping, records, series).
      config: the model's parameters and derived constants, JSON-serialisable; stored in
        the file (with the options) and part of the sweep's identity.
      init_fn: `(keys [M, 2], params [M], timing: dict) -> carry`; may add counts of its
        own work to timing (the driver times it, compilation apart).
      record_fn: `(carry, params) -> (carry, {name: [M, ...]})`, one record interval;
        traceable (the driver scans and compiles it).
      load_fn: `(saved, keys, params) -> carry` from a checkpoint's saved leaves (see
        `tree_from_saved`); save_fn: `carry -> pytree of arrays` to checkpoint.
      record_specs: {name: (per-member shape, numpy dtype)} of every record.
      steps_per_record: model steps per record interval (for the work count).
      n_warmup_records: record intervals run before recording (burn-in).
      n_records: record intervals recorded. time_per_record: model time units each.
      work_per_step: work per member per step (sites, grains); work_unit its name.
      phases: names of the (init, warm-up, run) phases in `Result.timing`.
      status_fn: optional `carry -> [M] int32` status bit masks (traceable).
      time_fn: optional `carry -> [M]` model time (for error messages).
      hooks: optional model-specific `Hooks`.
      static_key: hashable, everything `record_fn` depends on besides the shapes of its
        arguments (its static configuration), under which the driver keeps the compiled
        chunks for the life of the process (`jshear.run.compilation.cached`); None: compile
        for every sweep.
      config_since: config entries added after files were written without them: {key:
        the value those sweeps ran with}. A file that lacks the key is the same sweep
        as one with that value (it resumes, loads, merges).
      length_param: the config entry that sets the run's length (the model's
        `length_param`), which an extension of a finished sweep changes; None: such a
        sweep can't be extended.
    """

    model: str
    param_name: str
    param_values: np.ndarray
    options: SweepOptions
    config: dict
    init_fn: Callable
    record_fn: Callable
    load_fn: Callable
    save_fn: Callable
    record_specs: dict
    steps_per_record: int
    n_warmup_records: int
    n_records: int
    time_per_record: float
    work_per_step: int
    work_unit: str
    phases: tuple = ("init", "warmup", "run")
    status_fn: Callable | None = None
    time_fn: Callable | None = None
    hooks: Hooks = NO_HOOKS
    static_key: Any = None
    config_since: dict = dataclasses.field(default_factory=dict)
    length_param: str | None = None

    def __post_init__(self):
        check_int("n_records", self.n_records, minimum=1)
        check_int("n_blocks", self.n_blocks, minimum=1, maximum=self.n_records)
        check_int("chunk_blocks", self.options.chunk_blocks, minimum=1, maximum=self.n_blocks)
        missing = [name for name in self.record_names if name not in self.record_specs]
        if missing:
            raise ValueError(f"Program of model {self.model!r}: record_specs has no entry for "
                             f"the records {missing}")

    # -- the shared options ------------------------------------------------------------
    @property
    def seeds(self) -> tuple:
        return self.options.seeds

    @property
    def n_blocks(self) -> int:
        return self.options.n_blocks

    @property
    def record_names(self) -> tuple:
        return self.options.records

    @property
    def series_names(self) -> tuple:
        return self.options.series

    @property
    def n_members(self) -> int:
        return len(self.param_values) * len(self.seeds)

    # -- blocks and chunks -------------------------------------------------------------
    def block_edges(self) -> np.ndarray:
        """`[n_blocks + 1]` record index where each block starts (and the end): the
        records split as evenly as they go, so every block holds floor or ceil of
        n_records / n_blocks records and every record is in one block."""
        return (np.arange(self.n_blocks + 1) * self.n_records) // self.n_blocks

    def block_count(self) -> np.ndarray:
        """Records in each block `[n_blocks]`."""
        return np.diff(self.block_edges())

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.n_blocks / self.options.chunk_blocks)

    def chunk_blocks_of(self, k: int) -> tuple:
        """Blocks [b0, b1) of recording chunk k."""
        cb = self.options.chunk_blocks
        return k * cb, min((k + 1) * cb, self.n_blocks)

    def chunk_records(self, k: int) -> tuple:
        """Records [r0, r1) of recording chunk k."""
        b0, b1 = self.chunk_blocks_of(k)
        edges = self.block_edges()
        return int(edges[b0]), int(edges[b1])

    @property
    def chunk_len(self) -> int:
        """Record intervals per compiled chunk (static): the longest chunk's."""
        edges = self.block_edges()
        bounds = np.append(edges[::self.options.chunk_blocks], edges[-1])
        return int(np.max(np.diff(bounds)[:self.n_chunks]))

    @property
    def n_warmup_chunks(self) -> int:
        return math.ceil(self.n_warmup_records / self.chunk_len)

    def identity(self) -> dict:
        """Everything that defines the results: a resumed sweep must match it."""
        return dict(model=self.model, param_name=self.param_name,
                    param_values=[float(v) for v in self.param_values],
                    seeds=[int(s) for s in self.seeds], config=self.config)

    def is_identity(self, stored: str | None) -> bool:
        """Whether a file's stored identity (JSON) is this sweep's, entries of
        `config_since` that the file lacks counting as their values."""
        if stored is None:
            return False
        mine = json.dumps(self.identity(), sort_keys=True)
        if stored == mine:
            return True
        old = json.loads(stored)
        config = old.get("config", {})
        added = {k: v for k, v in self.config_since.items() if k not in config}
        return bool(added) and json.dumps(dict(old, config=dict(config, **added)),
                                          sort_keys=True) == mine


def batched_fns(init_one, record_one, status_one=None, time_one=None, key=None) -> dict:
    """Batched Program functions from single-member ones, by jax.vmap.

    Args:
      key: the static configuration the functions depend on (hashable; see
        `Program.static_key`): the compiled init is kept under it. None: not kept.

    Returns:
      dict with init_fn, record_fn, status_fn, time_fn, load_fn, save_fn for `Program`.
    """
    init_v = jax.jit(jax.vmap(init_one))

    def init_fn(keys, params, timing):
        del timing
        compiled = cached(None if key is None else (key, "init", shapes_of(keys, params)),
                          lambda: init_v.lower(keys, params).compile())
        return compiled(keys, params)

    def load_fn(saved, keys, params):
        return tree_from_saved(jax.eval_shape(init_v, keys, params), saved)

    return dict(init_fn=init_fn, record_fn=jax.vmap(record_one),
                status_fn=None if status_one is None else jax.vmap(status_one),
                time_fn=None if time_one is None else jax.vmap(time_one), load_fn=load_fn,
                save_fn=lambda carry: carry)


def leaf_names(tree) -> list:
    """The key path of each leaf of a pytree, as names of HDF5 datasets (e.g. "pos",
    "0.mu"): saved states are stored by key path, not by leaf index."""
    paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [jax.tree_util.keystr(path, simple=True, separator=".") or "leaf"
            for path, _ in paths]


def saved_leaves(tree) -> dict:
    """A pytree's leaves as host (numpy) arrays by key path (`leaf_names`): what a sweep
    file saves of a state."""
    leaves = jax.device_get(jax.tree_util.tree_leaves(tree))
    return {name: np.asarray(leaf) for name, leaf in zip(leaf_names(tree), leaves)}


def tree_from_saved(template, saved):
    """A pytree of the structure of `template` from saved leaves: a dict by key path
    (`leaf_names`; sweep files of format 2) or a list by leaf index (format 1). Shapes
    and dtypes come from the saved arrays.

    Raises:
      ValueError: the saved leaves don't fit the structure (naming what differs).
    """
    treedef = jax.tree_util.tree_structure(template)
    if isinstance(saved, dict):
        names = leaf_names(template)
        missing = [n for n in names if n not in saved]
        extra = [n for n in saved if n not in names]
        if missing or extra:
            raise ValueError(f"saved state: leaves {missing} are missing and {extra} are not "
                             f"part of this model's state; the file was written by another "
                             f"version of the model or is damaged")
        leaves = [saved[n] for n in names]
    else:
        leaves = list(saved)
        if len(leaves) != treedef.num_leaves:
            raise ValueError(f"saved state (sweep file format 1, leaves by index): "
                             f"{len(leaves)} leaves, this model's state has "
                             f"{treedef.num_leaves}; it can't be converted")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])


def member_keys(program: Program) -> jax.Array:
    """`[M, 2]` uint32 keys; member m = (parameter m // S, seed m % S).

    The key depends on the seed number only, so the same seed gives the same initial
    state at every parameter value (common random numbers across the sweep axis).
    """
    base = jax.random.PRNGKey(program.options.base_seed)
    keys = jnp.stack([jax.random.fold_in(base, s) for s in program.seeds])
    return jnp.tile(keys, (len(program.param_values), 1))


def member_params(program: Program, dtype) -> jax.Array:
    return jnp.asarray(np.repeat(program.param_values, len(program.seeds)), dtype=dtype)


def overflowed(codes) -> bool:
    """Whether any status code has the NEIGHBOR_OVERFLOW bit."""
    return bool(np.any(np.asarray(codes) & jstatus.NEIGHBOR_OVERFLOW))


GROWTH_TRIES = 12


def until_fits(attempt: Callable, grow: Callable, first: Any, *, timing: dict | None = None,
               tries: int = GROWTH_TRIES):
    """The one capacity-growth policy: `attempt(x) -> (out, overflowed)`; while it
    overflows, `x = grow(x)` and try again (counted in timing["neighbor_regrowths"]).

    Returns:
      (out, x) of the first attempt that fits, or of the last one (its status still
      flags the overflow, which the driver raises as a SimulationError).
    """
    x = first
    for attempt_no in range(tries):
        out, over = attempt(x)
        if not over or attempt_no == tries - 1:
            return out, x
        x = grow(x)
        if timing is not None:
            timing["neighbor_regrowths"] = timing.get("neighbor_regrowths", 0) + 1
