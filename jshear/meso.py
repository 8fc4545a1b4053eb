"""The mesoscopic 1D lattice model of shear bands (the source study's section 3).

A lattice of `size` sites along z; site i holds an effective friction coefficient mu_i,
initially uniform in [0, 1). One step is one shear-band time tau0:

1. sigma_onset = min_i mu_i (the homogeneous stress has loaded up to the weakest site);
2. during the band the stress rises by Delta: every site with mu_i < sigma_onset + Delta
   fails, and the weakest always does (all of them, in the rare case of a tie);
3. each failed site and its `radius` neighbours on each side get fresh uniform mu
   (`open` boundary: walls, the end sites have fewer neighbours; or `periodic`);
4. the step records the stress (`mean` = onset + Delta/2, `onset`, or `peak` =
   onset + Delta), the number of failed sites and n_sb, the number of clusters of
   adjacent failed sites (runs closer than `merge_gap` intact sites merged), where one
   cluster spanning the lattice counts 0.

Usage, one lattice:

    model = meso.lattice_model(80)
    state = model.init_fn(jax.random.key(0))
    state, record = model.step_fn(state, 0.1)

A whole study goes through `jshear.sweep("meso", delta=[...], seeds=8)`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jshear import _x64, observables
from jshear import params as jparams
from jshear import random as jrandom
from jshear._checks import check_choice, check_dtype, check_int
from jshear.models import ModelSpec, ObservableSpec
from jshear.run.options import build as build_program
from jshear.params import normalise, param
from jshear.run.program import Program, batched_fns

BOUNDARIES = ("open", "periodic")
MEASURES = ("mean", "onset", "peak")
RECORDS = ("stress", "n_failed", "n_sb")
OBSERVABLES = RECORDS + ("avalanche_sizes",)
RNGS = ("philox", "threefry")
_MEASURE_FACTOR = {"mean": 0.5, "onset": 0.0, "peak": 1.0}


def _pytree_dataclass(cls):
    """`cls` as a frozen dataclass registered as a pytree whose fields are all leaves
    (what jax-md's dataclass makes, without importing jax-md for the meso model)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree_dataclass
class MesoState:
    """State of one lattice.

    Attributes:
      mu: `[size]` effective friction coefficients, in [0, 1).
      key: uint32 `[2]` PRNG key; the fresh numbers of step t are a function of
        (key, t) alone.
      step: uint32 number of steps done.
    """

    mu: jax.Array
    key: jax.Array
    step: jax.Array


@_pytree_dataclass
class MesoRecord:
    """What one step records.

    Attributes:
      stress: macroscopic shear stress of the step (units of sigma_zz).
      n_failed: number of failed sites (int32).
      n_sb: number of shear bands, clusters of failed sites (int32).
    """

    stress: jax.Array
    n_failed: jax.Array
    n_sb: jax.Array


class MesoModel(NamedTuple):
    """The pure functions of one lattice.

    Attributes:
      init_fn: `key -> MesoState`, mu uniform in [0, 1).
      step_fn: `(state, delta) -> (state, record)`: one step, fresh numbers from the key.
      apply_fn: `(mu, delta, fresh) -> (mu, record)`: the deterministic rule, given the
        `[size]` uniform numbers of the step (refreshed sites take theirs); for tests.
    """

    init_fn: Callable
    step_fn: Callable
    apply_fn: Callable


def validate(size, radius=1, boundary="open", measure="mean", merge_gap=0):
    """Refuse bad static configuration with a clear ValueError."""
    check_int("L (lattice size)", size, minimum=3)
    check_int("r (neighbour radius)", radius, minimum=0)
    check_int("merge_gap", merge_gap, minimum=0, maximum=size - 1)
    check_choice("boundary", boundary, BOUNDARIES)
    check_choice("measure", measure, MEASURES)


def check_delta(delta) -> np.ndarray:
    """Delta values as a float array; each must be finite and >= 0."""
    arr = np.atleast_1d(np.asarray(delta, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"delta must be a number or a 1D list of numbers, got {delta!r}")
    bad = ~np.isfinite(arr) | (arr < 0)
    if np.any(bad):
        raise ValueError(f"delta must be finite and >= 0 (allowed range [0, inf)), "
                         f"got {arr[bad].tolist()}")
    return arr


def lattice_model(size: int, *, radius: int = 1, boundary: str = "open",
                  measure: str = "mean", merge_gap: int = 0,
                  dtype=jnp.float32, rng: str = "philox") -> MesoModel:
    """Build the pure functions of one lattice of the mesoscopic model.

    Args:
      size: number of sites L (>= 3).
      radius: sites refreshed on each side of a failed site (r, paper: 1).
      boundary: "open" (walls) or "periodic".
      measure: recorded stress: "mean" (onset + Delta/2), "onset" or "peak".
      merge_gap: failed sites separated by at most this many intact sites count as one
        band (0: the paper's literal rule, adjacent sites only).
      dtype: float dtype of mu and the stress.
      rng: generator of the fresh numbers: "philox" (`jshear.random`, Philox4x32-10,
        the fast default) or "threefry" (`jax.random`, about 1.7x slower here).

    Returns:
      MesoModel(init_fn, step_fn, apply_fn).
    """
    validate(size, radius, boundary, measure, merge_gap)
    check_choice("rng", rng, RNGS)
    dtype = check_dtype(dtype)
    periodic = boundary == "periodic"
    factor = _MEASURE_FACTOR[measure]

    def init_fn(key) -> MesoState:
        key, sub = jax.random.split(key)
        return MesoState(mu=jax.random.uniform(sub, (size,), dtype), key=key,
                         step=jnp.uint32(0))

    def fresh_numbers(key, step):
        if rng == "philox":
            return jrandom.uniform(key, step, size, dtype)
        return jax.random.uniform(jax.random.fold_in(key, step), (size,), dtype)

    def apply_fn(mu, delta, fresh):
        delta = jnp.asarray(delta, dtype)
        onset = jnp.min(mu)
        # `mu == onset` rather than an argmin: the weakest site(s) fail even when
        # Delta = 0 or onset + Delta rounds to onset, and the step runs 1.5x faster.
        failed = (mu < onset + delta) | (mu == onset)
        refresh = observables.dilate(failed, radius, periodic)
        record = MesoRecord(
            stress=onset + factor * delta,
            n_failed=jnp.sum(failed, dtype=jnp.int32),
            n_sb=observables.count_clusters(failed, periodic=periodic, merge_gap=merge_gap),
        )
        return jnp.where(refresh, fresh, mu), record

    def step_fn(state: MesoState, delta):
        mu, record = apply_fn(state.mu, delta, fresh_numbers(state.key, state.step))
        return MesoState(mu=mu, key=state.key, step=state.step + 1), record

    return MesoModel(init_fn=init_fn, step_fn=step_fn, apply_fn=apply_fn)


@_x64.scoped
def simulate(key, delta, *, steps: int, burn_in: int = 0, size: int = 80, **model_kwargs):
    """Run one lattice for `steps` steps and return the records after `burn_in`.

    A convenience for exploring one system; sweeps use `jshear.sweep("meso", ...)`.

    Returns:
      MesoRecord of arrays `[steps - burn_in]`.
    """
    check_int("steps", steps, minimum=1)
    check_int("burn_in", burn_in, minimum=0, maximum=steps - 1)
    check_delta(delta)
    model = lattice_model(size, **model_kwargs)

    @jax.jit
    def run(key, delta):
        state = model.init_fn(key)
        state, _ = jax.lax.scan(lambda s, _: (model.step_fn(s, delta)[0], None), state,
                                length=burn_in) if burn_in else (state, None)
        _, records = jax.lax.scan(lambda s, _: model.step_fn(s, delta), state,
                                  length=steps - burn_in)
        return records

    return run(key, jnp.asarray(delta))


@dataclasses.dataclass(frozen=True)
class MesoParams:
    """Parameters of the mesoscopic model (validated on construction).

    Attributes:
      L: lattice size (>= 3 sites).
      steps: total steps per lattice, burn-in included.
      burn_in: steps dropped before recording (0 <= burn_in < steps).
      r: sites refreshed on each side of a failed site (see `lattice_model`).
      boundary: the lattice ends, "open" or "periodic" (see `lattice_model`).
      measure: the recorded stress: "mean" (onset + Delta/2), "onset" or "peak" (see
        `lattice_model`).
      merge_gap: failed sites separated by at most this many intact sites count as one
        band (see `lattice_model`).
      dtype: "float32" (default) or "float64".
      rng: the generator of the fresh numbers (see `lattice_model`).
    """

    L: int = param(80, "lattice size (sites)")
    steps: int = param(20000, "total steps per lattice, burn-in included")
    burn_in: int = param(2000, "steps dropped before recording")
    r: int = param(1, "sites refreshed on each side of a failed site")
    boundary: str = param("open", "lattice ends", choices=BOUNDARIES)
    measure: str = param("mean", "recorded stress: onset + Delta/2, onset or peak",
                         choices=MEASURES)
    merge_gap: int = param(0, "failed sites separated by at most this many intact sites "
                              "count as one band")
    dtype: str = param("float32", "float dtype", choices=("float32", "float64"))
    rng: str = param("philox", "generator of the fresh numbers", choices=RNGS)

    def __post_init__(self):
        validate(self.L, self.r, self.boundary, self.measure, self.merge_gap)
        check_int("steps", self.steps, minimum=2)
        check_int("burn_in", self.burn_in, minimum=0)
        if self.steps <= self.burn_in:
            raise ValueError(f"steps must be > burn_in, got steps={self.steps}, "
                             f"burn_in={self.burn_in}")
        check_choice("rng", self.rng, RNGS)
        normalise(self, dtype=check_dtype(self.dtype).name)


def build(deltas, params: MesoParams, options):
    """The mesoscopic model as a sweep Program (`Model.build`)."""
    records = options.records
    model = lattice_model(params.L, radius=params.r, boundary=params.boundary,
                          measure=params.measure, merge_gap=params.merge_gap,
                          dtype=params.dtype, rng=params.rng)

    static_key = ("meso", params.L, params.r, params.boundary, params.measure,
                  params.merge_gap, params.dtype, params.rng, records)

    def init_one(key, delta):
        del delta
        return model.init_fn(key)

    def record_one(state, delta):
        state, rec = model.step_fn(state, delta)
        return state, {name: getattr(rec, name) for name in records}

    return Program(
        model="meso", param_name="delta", param_values=deltas, options=options,
        config=dict(jparams.stored(params), **options.stored()),
        **batched_fns(init_one, record_one, key=static_key), static_key=static_key,
        steps_per_record=1, n_warmup_records=params.burn_in,
        n_records=params.steps - params.burn_in, time_per_record=1.0,
        work_per_step=params.L, work_unit="site_updates", phases=MODEL.phases,
        record_specs={name: ((), np.dtype(params.dtype) if name == "stress" else np.int32)
                      for name in records},
    )


MODEL = ModelSpec(
    name="meso", title="mesoscopic model", axis="delta", axis_label=r"$\Delta$",
    params_type=MesoParams,
    # The paper's Fig. 4b/4d range, denser where n_sb and the stress turn.
    cli_axis=(0.001, 0.01, 0.03, 0.06, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0,
              1.2),
    cli_seeds=8, member_group="all",
    observables=ObservableSpec(available=OBSERVABLES, needs={"avalanche_sizes": ("stress",)},
                               needs_series={"avalanche_sizes": ("stress",)},
                               default_series=("stress",)),
    phases=("init", "burn_in", "run"), length_param="steps",
    figures={"n_sb": "meso_fig4b_nsb", "stress": "meso_fig4d_stress",
             "avalanches": "meso_fig5_avalanches"},
    check_axis=check_delta, build=build,
    default_discard=lambda params: 0.0,  # the burn-in is already dropped
)


def program(**kwargs):
    """The mesoscopic model as a sweep Program, from the keyword arguments of
    `jshear.sweep("meso", ...)`: `delta` (the sweep axis, >= 0), `seeds`, the shared
    options (`jshear.run.options`: seed, n_blocks, chunk_blocks, observables among "stress",
    "n_failed", "n_sb", "avalanche_sizes" (which stores the stress series), series) and
    the fields of `MesoParams`."""
    return build_program(MODEL, **kwargs)
