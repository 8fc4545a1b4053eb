"""The DEM shear scene as a sweep model: preparation (deposition, compression by the top
wall at the pressure, relaxation), then shear, recorded every `sample_every`."""

from __future__ import annotations

import dataclasses as std_dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses

from jshear.run import devices as jdevices
from jshear._checks import check_bool, check_float
from jshear import params as jparams
from jshear import status as jstatus
from jshear.dem import kernel
from jshear.dem import packings as jpackings
from jshear.dem.config import NEAR_MARGIN, WALL_SPACING, DemParams, SceneConfig, SystemConfig
from jshear.dem.pairs import attach_list, cutoff, grown, regrow
from jshear.dem.records import (DEFAULT_OBSERVABLES, DEFAULT_SERIES, NEEDS, NEEDS_SERIES,
                                OBSERVABLES, frame_fn, record_shapes, records_fn)
from jshear.dem.scene import relax_fn, scene_fn
from jshear.models import ModelSpec, ObservableSpec
from jshear.run.options import build as build_program
from jshear.run.program import Hooks, Program, overflowed, until_fits


def check_vw(vw) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(vw, dtype=float))
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"vw must be finite wall speeds >= 0 (allowed range [0, inf)), got {vw!r}")
    return arr


def _check_options(params: DemParams, options):
    if params.n_records < options.n_blocks:
        raise ValueError(f"duration must hold at least n_blocks = {options.n_blocks} samples of "
                         f"{params.sample_every:.4g}; got duration = {params.duration}")
    if "n_sb" in options.records and params.steps_per_record < 2:
        raise ValueError(f"sample_every must be >= 2 dt = {2 * params.dt:.4g} for n_sb (its "
                         f"plastic-event test compares the two halves of a window), got "
                         f"{params.sample_every:.4g}")


def _tile(x, P):
    return jnp.tile(x, (P,) + (1,) * (x.ndim - 1))


@functools.lru_cache(maxsize=None)
def _scene(sc: SceneConfig, cfg: SystemConfig):
    return jax.vmap(scene_fn(sc, cfg))


@functools.lru_cache(maxsize=None)
def _relax(sc: SceneConfig, cfg: SystemConfig):
    return relax_fn(sc, cfg)


def _prepare(cfg: SystemConfig, params: DemParams, states, timing: dict, group):
    """Compress and relax the deposited packings, `group` seeds at a time (the sweep's
    member group); rows that overflow grow and the preparation is redone (`until_fits`)."""
    n_seeds = states.pos.shape[0]
    # The seeds relax on the sweep's devices, a share each (one device outside a sweep).
    relax = jdevices.spread(_relax(params.scene(), cfg), n_seeds, group)
    widths = [params.max_neighbors]

    def attempt(width):
        carry = attach_list(cfg, states, width, timing)
        widths.append(carry.state.partner.shape[-2])  # attach_list may have grown it
        out, done, steps = jax.block_until_ready(relax(carry))
        steps = int(np.max(steps))  # the slowest seed's
        timing["prepare_particle_steps"] = (timing.get("prepare_particle_steps", 0)
                                            + steps * cfg.n_grains * n_seeds)
        return (out, done, steps), overflowed(out.state.status)

    (carry, done, steps), _ = until_fits(attempt, lambda _: grown(widths[-1]),
                                         params.max_neighbors, timing=timing)
    return carry, done, steps


def build(vws, params: DemParams, options, *, compiled_rebuild: bool = True,
          compiled_steps: bool = True, near_margin: float = NEAR_MARGIN) -> Program:
    """The DEM shear scene as a sweep Program (`Model.build`).

    compiled_rebuild, compiled_steps, near_margin: `SystemConfig`'s (False: the JAX
    rebuild, XLA's steps around the compiled contact step; for comparisons), in its
    static key.

    Raises:
      ValueError: bad options; contact_kernel="compiled" where the compiled kernel
        can't run on this machine (DemParams checks only the value).
    """
    _check_options(params, options)
    kernel.check_choice(params.contact_kernel)
    paths = dict(compiled_rebuild=compiled_rebuild, compiled_steps=compiled_steps,
                 near_margin=near_margin)
    cfg = params.system()._replace(**paths)
    seeds, P, S = options.seeds, len(vws), len(options.seeds)
    records = options.records
    scene = _scene(params.scene(), cfg)

    def init_scene(keys):
        return jdevices.spread(scene, keys.shape[0], options.member_group)(keys)
    cfg_shear = params.shear_system()._replace(**paths)
    record_fn = records_fn(cfg_shear, params.steps_per_record, records, params.profile(),
                           params.density)
    packing_meta = dict(jparams.packing_fields(params), seed=options.base_seed)
    # Recorded with a packing, not required to match: a packing may be sheared at
    # another dt or dtype (its floats are then rounded to this dtype).
    packing_info = dict(prepared_dt=params.dt, prepared_dtype=params.dtype,
                        prepared_skin=params.skin)
    if params.packings is not None:
        jpackings.check_file(params.packings, packing_meta, seeds)

    @functools.lru_cache(maxsize=None)
    def template():
        return jax.eval_shape(scene, jax.ShapeDtypeStruct((1, 2), jnp.uint32))

    def shear_start(states):
        if params.walls == "fixed":  # the wall is held where the preparation left it
            return dataclasses.replace(states, top_vz=jnp.zeros_like(states.top_vz))
        return states

    def tiled(carry):
        # Member m = (vw m // S, seed m % S): the S packings, shared by every vw.
        return jax.tree_util.tree_map(lambda x: _tile(x, P),
                                      dataclasses.replace(carry, state=shear_start(carry.state)))

    def init_fn(keys, vw, timing):
        if params.packings is not None:
            states = jpackings.read(cfg, params.packings, template(), seeds)
            timing["prepare_time_units"] = 0.0
            # A list of this sweep's width (at least the packing's occupancy).
            return tiled(attach_list(cfg, states, params.max_neighbors, timing))
        carry, done, steps = _prepare(cfg, params, init_scene(keys[:S]), timing,
                                         options.member_group)
        if not np.all(np.asarray(done)):
            bad = [seeds[i] for i in np.flatnonzero(~np.asarray(done))]
            warnings.warn(f"DEM preparation: seeds {bad} did not relax to E_kin/grain < "
                          f"{params.relax_ekin:g} within relax_time_max = "
                          f"{params.relax_time_max:g}", RuntimeWarning, stacklevel=4)
        timing["prepare_time_units"] = float(int(steps) * params.dt)
        # The time at the start of shear is 0 for every member.
        carry = dataclasses.replace(carry, state=dataclasses.replace(
            carry.state, time=jnp.zeros_like(carry.state.time)))
        return tiled(carry)

    def load_fn(saved, keys, vw):
        states = jpackings.states_from_saved(cfg, template(), saved)
        return attach_list(cfg, states, states.partner.shape[-2])

    def packing_fn(carry):
        return (jax.tree_util.tree_map(lambda x: x[:S], carry.state),
                dict(packing_meta, **packing_info))

    config = dict(jparams.stored(params), **params.derived(), **options.stored(),
                  weights={"n_sb": "plastic_events"} if "n_sb" in records else {})
    prof = params.profile()
    return Program(
        model="dem", param_name="vw", param_values=vws, options=options, config=config,
        init_fn=init_fn, record_fn=record_fn, load_fn=load_fn,
        save_fn=lambda carry: carry.state,
        record_specs={name: (shape, np.dtype(params.dtype))
                      for name, shape in record_shapes(records, prof).items()},
        steps_per_record=params.steps_per_record, n_warmup_records=0,
        n_records=params.n_records, time_per_record=params.sample_every,
        work_per_step=params.n_grains, work_unit="particle_steps",
        phases=MODEL.phases,
        status_fn=functools.partial(status_of, cfg_shear), time_fn=lambda carry: carry.state.time,
        static_key=("dem", cfg_shear, params.steps_per_record, records, prof, params.density),
        # Files written before the compiled kernel existed ran the pure-JAX step.
        # and before wall_spacing existed had the default spacing.
        config_since={"contact_kernel": "jax", "wall_spacing": WALL_SPACING},
        hooks=Hooks(grow_fn=functools.partial(regrow, cfg),
                    frame_fn=frame_fn(cfg) if params.frames else None,
                    packing_fn=packing_fn),
    )


def profile_z(result, discard: float = 0.0) -> np.ndarray:
    """Centres `[P, n_bins]` of the velocity-profile bins, in d above the bottom wall's
    grain centre line, for each v_w from its own seed- and time-mean gap after `discard`
    (time units). The bins divide the space between the walls' inner surfaces and follow
    the top wall; the packing dilates with v_w, so one gap for all would misplace them."""
    if "n_profile_bins" not in result.params:
        raise ValueError("this result has no velocity profile")
    if "gap" not in result.blocks:
        raise ValueError("profile_z needs the gap record (observables=[..., 'gap'])")
    n_bins = int(result.params["n_profile_bins"])
    rw = 0.5 * float(result.params["wall_grain_diameter"])
    gap = np.asarray(result.mean("gap", discard), float)[:, None]
    return rw + (np.arange(n_bins) + 0.5) / n_bins * (gap - 2 * rw)


def strain(result) -> np.ndarray:
    """Shear strain `[P, T]` at each record time: 2 v_w t / gap, with the time- and
    seed-mean gap of each v_w."""
    gap = result.mean("gap")
    return 2 * result.param_values[:, None] * result.data["time"][None, :] / gap[:, None]


def default_discard(params: dict) -> float:
    """The start-up transient left out of plotted averages: the first quarter."""
    return 0.25 * float(params["duration"])


MODEL = ModelSpec(
    name="dem", title="DEM", axis="vw", axis_label=r"$v_w$", params_type=DemParams,
    cli_axis=(0.1, 0.3, 1.0, 3.0), cli_seeds=2,
    # One member at a time on a CPU keeps its arrays in cache: 2x the throughput of 8
    # vmapped members of 800 grains on one core (benchmarks/RESULTS.md).
    member_group="auto",
    observables=ObservableSpec(available=OBSERVABLES, needs=NEEDS, needs_series=NEEDS_SERIES,
                               default_series=DEFAULT_SERIES, default=DEFAULT_OBSERVABLES),
    phases=("prepare", "warmup", "shear"), length_param="duration",
    figures={"n_sb": "dem_fig4a_nsb", "stress": "dem_fig4c_stress",
             "avalanches": "dem_fig2_avalanches", "transients": "dem_fig1_transients",
             "profiles": "dem_fig3_profiles", "ekin": "dem_fig6_ekin",
             "snapshot": "dem_snapshot"},
    check_axis=check_vw, build=build, default_discard=default_discard, compare_with="meso",
    extras={"profile_z": profile_z, "strain": strain, "pad_packings": jpackings.pad},
)


def status_of(cfg: SystemConfig, carry):
    """The members' status codes `[M]`, with BOX_REACHED where the top wall has risen to
    the box's height box_z (or to within the candidates' cutoff of the bottom wall's
    image across the z-periodic box): the scene assumes the box is never reached, and
    above it the cell list no longer holds the top wall's grains, so that grains pass
    through it ("escape", as a consequence)."""
    state = carry.state
    reach = min(cfg.box_z, cfg.box_z + cfg.z_bottom - cutoff(cfg))
    return state.status | jnp.where(state.top_z >= reach, jstatus.BOX_REACHED, 0).astype(
        state.status.dtype)


def program(*, _compiled_rebuild: bool = True, _compiled_steps: bool = True,
            _near_margin: float = NEAR_MARGIN, **kwargs) -> Program:
    """The DEM shear scene as a sweep Program, from the keyword arguments of
    `jshear.sweep("dem", ...)`: `vw` (the sweep axis: wall speeds >= 0, bottom wall +vw
    and top wall -vw in x), `seeds` (each seed is its own packing, prepared once and
    sheared at every vw), the shared options (`jshear.run.options`: seed, n_blocks,
    chunk_blocks, member_group, observables, series) and the fields of `DemParams`.

    observables: what to compute and store (each as block sums, for means with errors):
    stress (mean of both walls), stress_top, stress_bottom (shear force / (lx P)),
    normal_stress (sigma_zz from the walls), ekin, ekin_rot (bulk kinetic energies), gap
    (wall centre lines), inertial_number (2 v_w / gap * d / sqrt(P / rho), d = 1),
    velocity_profile (mean v_x per z bin, `[n_bins]`), profile_count (the mean number of
    grains per bin, `[n_bins]`; only when asked for), n_sb (shear bands per window with
    a plastic event; stores n_sb and plastic_events), avalanche_sizes (stores the stress
    series). Nothing else is computed. series: None keeps those of stress, ekin,
    ekin_rot, gap, inertial_number, velocity_profile, n_sb, plastic_events that are
    computed (velocity_profile costs n_bins floats per sample: drop it at paper scale).
    member_group: "auto" (default): 1 on a CPU, all members on a GPU.

    _compiled_rebuild, _compiled_steps: private, for tests and benchmarks that compare
    paths: False keeps the JAX rebuild, or XLA's steps, around the compiled contact step
    (`SystemConfig.compiled_rebuild`, `compiled_steps`: part of the program's static key).
    _near_margin: private, the compiled steps' near-list margin (`SystemConfig.near_margin`,
    >= 0; 0: no near list), for the benchmarks that choose its default.
    """
    paths = dict(compiled_rebuild=check_bool("_compiled_rebuild", _compiled_rebuild),
                 compiled_steps=check_bool("_compiled_steps", _compiled_steps),
                 near_margin=check_float("_near_margin", _near_margin, minimum=0.0,
                                         maximum=1.0))
    return build_program(std_dataclasses.replace(MODEL, build=functools.partial(build, **paths)),
                         **kwargs)
