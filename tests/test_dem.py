"""DEM engine: contact law physics, history, conservation, batching, errors."""

import inspect
import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jshear import _x64
import jshear
from conftest import DEM_SMALL, PATHS
from jshear import dem
from jshear.dem import contact
from jshear.dem import kernel
from jshear.dem.config import PACKED_FRACTION, scene_geometry

MEAN_MASS = math.pi / 4


def _law(restitution=0.5, mu=0.3, kn=1e4, limit_damping=True):
    gamma_n, t_c = contact.collision(kn, MEAN_MASS / 2, restitution, limit_damping)
    return contact.ContactLaw(kn, 2 / 7 * kn, gamma_n, 0.5 * gamma_n, mu, limit_damping), t_c


@pytest.mark.heavy
@pytest.mark.parametrize("limit_damping", [True, False])
@pytest.mark.parametrize("restitution", [0.5, 0.9])
def test_head_on_restitution_and_duration(dtype, limit_damping, restitution):
    law, t_c = _law(restitution, limit_damping=limit_damping)
    dt = t_c / 1000  # resolve the contact time to 0.1 %
    pos = np.array([[4.0, 5.0], [4.0 + 1.0 + 1e-3, 5.0]])
    vel = np.array([[0.5, 0.0], [-0.5, 0.0]])
    run, carry = dem.free_grains(pos, vel, [0.5, 0.5], law=law, dt=dt, box=(20.0, 20.0),
                                 dtype=dtype.name)
    _, traj = run(carry, int(1.6 * t_c / dt))
    x = np.asarray(traj["pos"])[:, :, 0]
    touching = (x[:, 1] - x[:, 0]) < 1.0
    v = np.asarray(traj["vel"])[-1, :, 0]
    e = -(v[1] - v[0]) / (-1.0)
    assert e == pytest.approx(restitution, rel=0.01)
    assert touching.sum() * dt == pytest.approx(t_c, rel=0.02)
    assert np.asarray(traj["pos"]).dtype == dtype


def _pressed_pair(load_fraction, mu=0.3, steps=20000, dtype=np.float64):
    """Grain i pressed onto a fixed grain j (normal overlap held), pulled tangentially by
    load_fraction * mu * F_n, no rotation; integrated with the jshear contact law."""
    law, t_c = _law(0.5, mu=mu)
    dt = t_c / 50
    m = MEAN_MASS
    overlap = 1e-3
    fn = law.kn * overlap
    load = load_fraction * mu * fn

    def step(carry, _):
        x, v, xi = carry
        dx, dz = jnp.asarray(0.0, dtype), jnp.asarray(1.0 - overlap, dtype)
        dxp = dx - 0.0  # i above j: r_ij = (x_i - x_j, z_i - z_j)
        fx, fz, _, xi_x, xi_z, _, fn_out = contact.pair_force(
            law, dxp + x, dz, v, jnp.zeros((), dtype), 0.0, 0.0, 0.5, 0.5, m / 2 * 2,
            xi[0], xi[1], dt)
        v = v + dt * (fx + load) / m
        x = x + dt * v
        return (x, v, jnp.stack([xi_x, xi_z])), (x, fx, fn_out)

    with _x64.scope():  # the law called directly, in float64
        init = (jnp.zeros((), dtype), jnp.zeros((), dtype), jnp.zeros(2, dtype))
        _, (x, ft, fn_out) = jax.lax.scan(step, init, None, length=steps)
        return np.asarray(x), np.asarray(ft), np.asarray(fn_out), load, law


def test_below_coulomb_limit_sticks():
    x, ft, fn, load, law = _pressed_pair(0.5)
    # The spring takes the load: the displacement settles at load / kt, no creep.
    late = x[len(x) // 2:]
    assert np.ptp(late) < 1e-3 * load / law.kt
    assert late.mean() == pytest.approx(load / law.kt, rel=0.05)
    assert np.all(np.abs(ft) <= law.mu * np.abs(fn) * (1 + 1e-12))


def test_above_coulomb_limit_slides_at_mu_fn():
    x, ft, fn, load, law = _pressed_pair(1.5)
    sliding = slice(len(x) // 4, None)
    np.testing.assert_allclose(np.abs(ft[sliding]), law.mu * np.abs(fn[sliding]), rtol=1e-9)
    # Constant acceleration (load - mu F_n) / m: x grows quadratically.
    assert x[-1] > 10 * x[len(x) // 2] / 4


def test_tangential_force_never_exceeds_coulomb(dtype):
    rng = np.random.default_rng(0)
    law, _ = _law(0.5)
    n = 20000
    a = lambda *s: jnp.asarray(rng.normal(size=s), dtype)
    theta = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(0.9, 1.0, n)
    with _x64.scope():  # the law called directly (float64 needs x64)
        dx, dz = jnp.asarray(r * np.cos(theta), dtype), jnp.asarray(r * np.sin(theta), dtype)
        fx, fz, _, xi_x, xi_z, _, fn = contact.pair_force(
            law, dx, dz, a(n), a(n), a(n), a(n), 0.5, 0.5, MEAN_MASS / 2, 0.01 * a(n),
            0.01 * a(n), 4e-4)
    assert fx.dtype == dtype
    # Tangential part: remove the normal component along (dx, dz).
    nx, nz = np.asarray(dx) / r, np.asarray(dz) / r
    f_par = np.asarray(fx) * nx + np.asarray(fz) * nz
    f_t = np.hypot(np.asarray(fx) - f_par * nx, np.asarray(fz) - f_par * nz)
    tol = {np.dtype(np.float32): 1e-5, np.dtype(np.float64): 1e-12}[dtype]
    assert np.all(f_t <= law.mu * np.abs(np.asarray(fn)) * (1 + tol) + tol)
    # The sample holds sliding contacts (at the cap), so the bound was really tested.
    assert np.mean(f_t >= law.mu * np.abs(np.asarray(fn)) * (1 - 1e-3)) > 0.05


def _gas(n_side=6, seed=0, mu=0.3, restitution=0.5, dtype="float64", max_neighbors=10, skin=0.3,
         friction=None, contact_kernel="auto"):
    rng = np.random.default_rng(seed)
    law, t_c = _law(restitution, mu=mu)
    spacing = 1.02
    g = np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side)), -1).reshape(-1, 2) * spacing + 1.0
    radius = rng.uniform(0.45, 0.5, len(g))
    vel = rng.normal(0, 0.5, g.shape)
    box = (n_side * spacing, n_side * spacing)
    return dem.free_grains(g, vel, radius, law=law, dt=t_c / 50, box=box, dtype=dtype,
                           max_neighbors=max_neighbors, skin=skin, friction=friction,
                           contact_kernel=contact_kernel), law, radius


def _head_on_pairs(dt_over_t_c: float, n_pairs: int = 64):
    """`n_pairs` elastic head-on collisions of equal discs (d = 1, closing speed 1, no
    friction, no damping), far apart in one periodic box and each starting its contact at
    another phase of the step (the gaps span one step of dt = t_c/50), integrated at dt =
    dt_over_t_c * t_c for the same time: approach, contact and 1.5 t_c of separation.

    Returns:
      (deviation, residual, steps in contact): `[n_pairs]` each pair's largest relative
      energy error over the run (kinetic plus spring energy kn overlap^2 / 2), its error
      after the collision, and the number of steps its grains overlap.
    """
    law, t_c = _law(1.0, mu=0.0)
    k = np.arange(n_pairs)
    gap = (1 + k / n_pairs) * t_c / 50
    z = 1.0 + 2.0 * k
    pos = np.concatenate([np.stack([np.full(n_pairs, 1.0), z], -1),
                          np.stack([2.0 + gap, z], -1)])
    vel = np.repeat([[0.5, 0.0], [-0.5, 0.0]], n_pairs, axis=0)
    dt = dt_over_t_c * t_c
    run, carry = dem.free_grains(pos, vel, np.full(2 * n_pairs, 0.5), law=law, dt=dt,
                                 box=(4.0, 2.0 * n_pairs), dtype="float64")
    _, traj = run(carry, int(round((t_c / 25 + 2.5 * t_c) / dt)))
    x, v = np.asarray(traj["pos"]), np.asarray(traj["vel"])
    assert np.asarray(traj["omega"]).shape[-1] == 0  # no friction: no rotation is carried
    a, b = slice(0, n_pairs), slice(n_pairs, None)
    overlap = np.clip(1.0 - np.linalg.norm(x[:, b] - x[:, a], axis=-1), 0, None)  # [T, pairs]
    mass = np.pi / 4
    kinetic = 0.5 * mass * ((v[:, a] ** 2).sum(-1) + (v[:, b] ** 2).sum(-1))
    energy = kinetic + 0.5 * law.kn * overlap**2
    error = energy / (0.25 * mass) - 1
    assert np.all(v[-1, a, 0] < 0) and np.all(overlap[-1] == 0)  # each pair bounced apart
    return np.abs(error).max(0), np.abs(error[-1]), (overlap > 0).sum(0)


@pytest.mark.heavy
def test_energy_error_falls_as_dt_squared_without_damping_and_friction():
    """Velocity Verlet promises an energy error of O(dt^2), bounded, with no drift: at dt
    and dt/2 over the same time, the error during a contact falls 4-fold. What is left
    after a collision falls at least as fast (it comes from the contact's start and end
    inside a step: measured 8-fold, O(dt^3)). In float64: in float32 the rounding of the
    positions (~1e-6 of an overlap ~3e-3) flattens the ratio at dt = t_c/100 (measured 3.0).

    Measured (64 pairs): RMS largest error 8.09e-4 at t_c/50, 2.02e-4 at t_c/100, ratio
    3.996; residual ratio 8.0."""
    coarse, fine = _head_on_pairs(1 / 50), _head_on_pairs(1 / 100)
    assert np.all(coarse[2] >= 45) and np.all(fine[2] >= 95)  # contacts resolved, t_c each
    rms = lambda e: np.sqrt(np.mean(e**2))
    ratio = rms(coarse[0]) / rms(fine[0])
    assert 3 < ratio < 5.5, (ratio, rms(coarse[0]), rms(fine[0]))
    assert 1e-4 < rms(coarse[0]) < 1e-2  # the contact's O(dt^2) oscillation, well above rounding
    assert rms(coarse[1]) / rms(fine[1]) > 3, (rms(coarse[1]), rms(fine[1]))


@pytest.mark.heavy
@pytest.mark.parametrize("path", PATHS)
def test_history_same_whether_rebuilt_every_step_or_rarely(path):
    (run_rare, carry_rare), _, _ = _gas(seed=1, skin=0.5, contact_kernel=path)
    # moves > skin/2: rebuild every step
    (run_often, carry_often), _, _ = _gas(seed=1, skin=1e-6, contact_kernel=path)
    _, a = run_rare(carry_rare, 3000)
    _, b = run_often(carry_often, 3000)
    np.testing.assert_allclose(np.asarray(a["pos"]), np.asarray(b["pos"]), rtol=0, atol=1e-12)
    # The history of each (grain, partner) pair is the same.
    compared = 0
    for t in range(0, 3000, 100):
        ha = _history_by_pair(np.asarray(a["partner"][t]), np.asarray(a["xi"][t]))
        hb = _history_by_pair(np.asarray(b["partner"][t]), np.asarray(b["xi"][t]))
        assert ha.keys() == hb.keys()
        for k in ha:
            np.testing.assert_allclose(ha[k], hb[k], rtol=0, atol=1e-14)
        compared += len(ha)
    assert compared > 50  # many contacts with history were compared


def _history_by_pair(partner, xi):
    """{(grain, partner): xi} from the slot-major `[W, n]` / `[2, W, n]` arrays."""
    out = {}
    for s in range(partner.shape[0]):
        for i in range(partner.shape[1]):
            if np.any(xi[:, s, i] != 0):
                out[(i, int(partner[s, i]))] = xi[:, s, i]
    return out


@pytest.mark.heavy
@pytest.mark.parametrize("path", PATHS)
def test_pair_list_overflow_grows_the_rows(path):
    """The law runs once per pair from a list of 0.4 W n pairs. On this square lattice
    every grain has 4 partners within reach (2 n pairs): rows of W = 4 slots hold them,
    but their pair list (58 < 72) does not. The overflow is flagged, the rows grow, and
    the run is the one of wide rows (never a dropped pair)."""
    (run_narrow, carry_narrow), _, _ = _gas(seed=4, max_neighbors=4, contact_kernel=path)
    (run_wide, carry_wide), _, _ = _gas(seed=4, max_neighbors=10, contact_kernel=path)
    assert carry_narrow.state.partner.shape[-2] > 4
    assert int(carry_narrow.state.status[0]) == 0
    n_pairs = int(np.sum(carry_narrow.state.partner[0] < 36)) // 2
    assert n_pairs == 72
    _, narrow = run_narrow(carry_narrow, 300)
    _, wide = run_wide(carry_wide, 300)
    np.testing.assert_allclose(np.asarray(narrow["pos"]), np.asarray(wide["pos"]), rtol=0,
                               atol=1e-12)


def test_free_grains_steps_refused_before_running():
    (run, carry), _, _ = _gas(seed=5)
    with pytest.raises(ValueError, match=r"steps must be in \[1, inf\], got 0"):
        run(carry, 0)
    with pytest.raises(ValueError, match="steps must be an integer, got 2.5"):
        run(carry, 2.5)


@pytest.mark.heavy
def test_pair_history_antisymmetric():
    (run, carry), _, _ = _gas(seed=2)
    _, traj = run(carry, 1000)
    h = _history_by_pair(np.asarray(traj["partner"][-1]), np.asarray(traj["xi"][-1]))
    assert len(h) > 5
    for (i, j), v in h.items():
        np.testing.assert_allclose(h[(j, i)], -v, rtol=1e-12, atol=1e-15)


# --- The shear scene ----------------------------------------------------------------

SMALL = DEM_SMALL


@pytest.fixture()
def small_sweep(dem_small):
    return dem_small


def test_shear_sweep_records_and_physics(small_sweep):
    res = small_sweep
    assert res.model == "dem" and res.complete
    assert res.data["stress"].shape == (2, 2, 30)
    t = res.timing
    for key in ("compile_s", "prepare_s", "shear_s", "shear_particle_steps", "io_s"):
        assert key in t
    steps_per_sample = round(res.params["sample_every"] / res.params["dt"])
    assert t["shear_particle_steps"] == 4 * 60 * 30 * steps_per_sample
    # The walls carry the load: in slow shear (the top wall barely accelerates) the
    # normal stress is the pressure; the shear stress is positive and below the
    # Coulomb-like bound of a frictional packing. (At v_w = 1 a 60-grain packing dilates
    # within these 3 time units, so its wall stress is not yet P.)
    assert res.mean("normal_stress", discard=1.0)[0] == pytest.approx(1.0, abs=0.15)
    stress = res.mean("stress", discard=1.0)
    assert np.all(stress > 0.05) and np.all(stress < 1.0)
    # Faster walls, more kinetic energy.
    ekin = res.mean("ekin", discard=1.0)
    assert ekin[1] > 10 * ekin[0]
    # Two seeds are two packings.
    assert not np.allclose(res.data["gap"][0, 0], res.data["gap"][0, 1])


@pytest.mark.heavy
def test_vmap_equals_loop_and_seed_reproducible(small_sweep, dem_small_file):
    single = jshear.sweep("dem", vw=[1.0], seeds=[1], **SMALL)
    np.testing.assert_allclose(single.data["stress"][0, 0], small_sweep.data["stress"][1, 1],
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(single.data["gap"][0, 0], small_sweep.data["gap"][1, 1],
                               rtol=1e-12)
    # All four members vmapped in one group against members run alone (a loop).
    kw = dict(SMALL, packings=dem_small_file, duration=1.0, n_blocks=2)
    vmapped = jshear.sweep("dem", vw=[0.1, 1.0], seeds=2, member_group="all", **kw)
    for p, s in ((0, 1), (1, 0)):
        alone = jshear.sweep("dem", vw=[[0.1, 1.0][p]], seeds=[s], **kw)
        for name in ("stress", "gap", "ekin"):
            np.testing.assert_allclose(alone.data[name][0, 0], vmapped.data[name][p, s],
                                       rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.mark.heavy
def test_member_groups_equal_one_vmapped_batch(dem_small_file):
    # Members one after another (and in groups of 3: one group padded) inside the
    # compiled chunk, or all vmapped together: the same runs.
    kw = dict(SMALL, vw=[0.1, 1.0], seeds=2, packings=dem_small_file)
    together = jshear.sweep("dem", member_group="all", **kw)
    for group in (1, 3):
        grouped = jshear.sweep("dem", member_group=group, **kw)
        for name in ("stress", "gap", "ekin"):
            np.testing.assert_allclose(grouped.data[name], together.data[name], rtol=1e-9,
                                       atol=1e-12)


def test_dem_resume_equals_uninterrupted(tmp_path, small_sweep, dem_small_file):
    path = tmp_path / "dem.h5"
    kw = dict(SMALL, vw=[0.1, 1.0], seeds=2, out=path, packings=dem_small_file)
    part = jshear.sweep("dem", max_chunks=1, **kw)
    assert not part.complete
    resumed = jshear.sweep("dem", **kw)
    uninterrupted = jshear.sweep("dem", **dict(kw, out=tmp_path / "whole.h5"))
    for name in ("stress", "gap", "ekin", "velocity_profile"):
        np.testing.assert_array_equal(resumed.data[name], uninterrupted.data[name])
    np.testing.assert_allclose(resumed.data["stress"], small_sweep.data["stress"], rtol=1e-9,
                               atol=1e-12)


def test_packings_reused_from_a_sweep_file(small_sweep, dem_small_file):
    again = jshear.sweep("dem", vw=[1.0], seeds=[1], packings=dem_small_file, **SMALL)
    assert again.timing.get("prepare_particle_steps", 0) == 0  # nothing was prepared
    assert again.timing["prepare_time_units"] == 0.0
    # The same packing sheared the same way: the same run (to rounding of the new list).
    np.testing.assert_allclose(again.data["gap"][0, 0], small_sweep.data["gap"][1, 1],
                               rtol=1e-9)
    with pytest.raises(ValueError, match=r"prepared with other parameters: mu: file 0.3, asked 0.5"):
        jshear.sweep("dem", vw=[1.0], seeds=[1], packings=dem_small_file, **dict(SMALL, mu=0.5))
    with pytest.raises(ValueError, match=r"has no packing for seeds \[7\]; it holds seeds \[0, 1\]"):
        jshear.sweep("dem", vw=[1.0], seeds=[1, 7], packings=dem_small_file, **SMALL)
    with pytest.raises(FileNotFoundError, match="packings: no such sweep file"):
        jshear.sweep("dem", vw=[1.0], seeds=[1], packings="/nonexistent.h5", **SMALL)


def _history_per_slot(partner, xi_pair, n_total):
    """Reference (plain numpy) of the per-slot layout `[2, W, n]` of a per-pair history
    `[2, P]`: the pairs are the slots (s, i) with i < partner < n_total in the order
    s * n + i; the partner's slot holding i gets the reaction (minus)."""
    width, n = partner.shape
    out = np.zeros((2, width, n))
    pairs = [(s, i) for s in range(width) for i in range(n) if i < partner[s, i] < n_total]
    for p, (s, i) in enumerate(pairs):
        j = int(partner[s, i])
        out[:, s, i] = xi_pair[:, p]
        if j < n:
            out[:, list(partner[:, j]).index(i), j] = -xi_pair[:, p]
    return out


def test_packings_with_history_per_slot_load_to_the_same_run(tmp_path, dem_small_file):
    """Packings (and checkpoints) written before the history was kept per pair hold it per
    row slot; they load to exactly the run of the same packings in today's layout."""
    import shutil

    import h5py
    old = tmp_path / "old-layout.h5"
    shutil.copy(dem_small_file, old)
    with h5py.File(old, "r+") as f:
        group = f["packings"]
        i_xi = "xi"  # leaves by key path (sweep file format 2)
        partner, xi = group["partner"][()], group[i_xi][()]
        n = partner.shape[-1]
        n_total = int(partner.max())
        assert xi.ndim == 3 and np.count_nonzero(xi) > 0  # [seeds, 2, P], some history
        slots = np.stack([_history_per_slot(p, x, n_total) for p, x in zip(partner, xi)])
        assert slots.shape == (len(partner), 2) + partner.shape[1:] and n == slots.shape[-1]
        del group[str(i_xi)]
        group.create_dataset(str(i_xi), data=slots)
    kw = dict(DEM_SMALL, vw=[1.0], seeds=[1])
    a = jshear.sweep("dem", packings=dem_small_file, **kw)
    b = jshear.sweep("dem", packings=old, **kw)
    for name in ("stress", "gap", "ekin_rot"):
        np.testing.assert_array_equal(a.data[name], b.data[name])
    # A history of neither layout is refused with what it is, not a reshape error.
    with h5py.File(old, "r+") as f:
        del f["packings"][str(i_xi)]
        f["packings"].create_dataset(str(i_xi), data=slots[..., :-1])
    with pytest.raises(ValueError, match=r"tangential history xi has shape \(1, 2, "):
        jshear.sweep("dem", packings=old, **kw)


@pytest.mark.heavy
def test_neighbour_overflow_grows_and_matches(dem_small_file):
    kw = dict(SMALL, vw=[1.0], seeds=[0], packings=dem_small_file)
    small_w = jshear.sweep("dem", max_neighbors=4, **kw)
    big_w = jshear.sweep("dem", max_neighbors=24, **kw)
    # Four slots overflow at once: the list grew (and the run was redone), never truncated.
    assert small_w.timing["neighbor_regrowths"] >= 1
    assert "neighbor_regrowths" not in big_w.timing
    # Not bitwise equal: XLA compiles the law differently for other widths (FMA
    # contraction), and the packing amplifies rounding (measured: 0.2 % in the gap).
    # A contact lost to a truncated list would let grains pass through each other.
    np.testing.assert_allclose(small_w.mean("gap"), big_w.mean("gap"), rtol=1e-2)
    np.testing.assert_allclose(small_w.mean("normal_stress"), big_w.mean("normal_stress"),
                               atol=0.3)


@pytest.mark.parametrize("kwargs,match", [
    (dict(dt=0.01), r"dt must be in \(0, t_c/5"),
    (dict(kn=0.0), r"kn must be finite and in \(0"),
    (dict(restitution=0.0), r"restitution must be finite and in \(0, 1\]"),
    (dict(restitution=1.5), r"restitution must be finite and in \(0, 1\]"),
    (dict(mu=-0.1), r"mu must be finite and in \[0"),
    (dict(n_grains=20), r"n_grains too small for lx"),
    (dict(lx=4.0), r"lx must be >= 3 neighbour cutoffs"),
    (dict(vw=[-1.0]), r"vw must be finite wall speeds >= 0"),
    (dict(vw=[float("nan")]), r"vw must be finite wall speeds >= 0"),
    (dict(polydispersity=0.6), r"polydispersity must be finite and in \[0, 0.5\]"),
    (dict(duration=0.1), r"duration must hold at least n_blocks"),
    (dict(observables=("stress", "gapp")), r"observables must be one of"),
    (dict(member_group=0), r"member_group must be 'auto', 'all' or an int >= 1; got 0"),
    (dict(member_group="some"), r"member_group must be 'auto', 'all' or an int >= 1"),
])
def test_bad_parameters_refused(kwargs, match):
    params = dict(SMALL, vw=[0.1], seeds=1)
    params.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jshear.sweep("dem", **params)


@pytest.mark.heavy
def test_blow_up_is_a_clear_error():
    # A soft contact under the load: overlaps of order the grain size are flagged.
    with pytest.raises(jshear.SimulationError, match=r"overlap above the allowed threshold") as err:
        jshear.sweep("dem", vw=[1.0], seeds=[3], **dict(SMALL, kn=3.0, relax_time_max=20.0))
    assert err.value.member["seed"] == 3


def test_a_packing_dilated_to_the_box_is_named_as_such():
    # Sheared this fast (I ~ 1) the 60 grains become a gas that lifts the top wall to the
    # z-periodic box's height within ~7 time units; the error says so, not only that a
    # grain escaped (which follows from it), and the status of the state holds the bit.
    from jshear import status as jstatus
    from conftest import DEM_SCENE
    with pytest.raises(jshear.SimulationError, match=r"the top wall rose to the box's height") as err:
        jshear.sweep("dem", vw=[10.0], seeds=[0], duration=20.0, sample_every=0.1,
                     n_blocks=20, progress=False, **DEM_SCENE)
    assert err.value.code & jstatus.BOX_REACHED
    assert err.value.time < 15.0


def _phase_mean_restitution(kn, dtype, n_pairs=16, restitution=0.5, seed=0):
    """Head-on collisions of n_pairs pairs at the automatic dt = t_c/50, each starting at
    a random phase of the time step; returns the measured restitution of each pair."""
    law, t_c = _law(restitution, kn=kn)
    dt = t_c / 50
    gaps = np.random.default_rng(seed).uniform(0, 1.0, n_pairs) * dt
    pos, vel = [], []
    for k in range(n_pairs):
        pos += [[3.0 * k + 2.0, 5.0], [3.0 * k + 3.0 + 1e-4 + gaps[k], 5.0]]
        vel += [[0.5, 0.0], [-0.5, 0.0]]
    run, carry = dem.free_grains(np.array(pos), np.array(vel), np.full(2 * n_pairs, 0.5),
                                 law=law, dt=dt, box=(3.0 * n_pairs + 4, 20.0), dtype=dtype)
    _, traj = run(carry, int(1.6 * t_c / dt) + int(2e-3 / dt) + 2)
    v = np.asarray(traj["vel"])[-1, :, 0].reshape(n_pairs, 2)
    return v[:, 1] - v[:, 0]


@pytest.mark.heavy
@pytest.mark.parametrize("kn", [1e4, pytest.param(1e5, marks=pytest.mark.slow),
                                pytest.param(1e6, marks=pytest.mark.slow), 1e7])
def test_stiff_contacts_keep_restitution_at_automatic_dt(kn, dtype):
    """At dt = t_c/50 one collision's restitution depends on where in a step the contact
    starts (measured: up to 2 % off); the mean over start phases is within 1 % in
    float64 for kn up to 1e7, and in float32 up to 1e6. At kn = 1e7 float32 is off by 2 %
    (measured), and the DEM scene refuses it (its overlaps under the pressure are below
    the float32 rounding of its positions)."""
    e = _phase_mean_restitution(kn, dtype.name)
    assert np.all(np.isfinite(e)) and np.all(np.abs(e - 0.5) < 0.035)  # stable, every pair
    if dtype == np.float64 or kn <= 1e6:
        assert e.mean() == pytest.approx(0.5, rel=0.01)
    if dtype == np.float32 and kn >= 1e6:
        with pytest.raises(ValueError, match="float32' cannot resolve the contacts"):
            dem.program(vw=[1.0], seeds=1, kn=kn, dtype="float32")


@pytest.mark.heavy
@pytest.mark.parametrize("path", PATHS)
def test_frictionless_carries_no_history_or_rotation(path):
    """mu = 0: the tangential force is exactly zero whatever the history, so the system
    carries neither: xi is [0, W, n], omega/torque/inertia [0]; and the trajectory is
    that of the full frictional code path run with mu = 0, to rounding. (Not bitwise:
    they are two compiled programs, and XLA's CPU compiler fuses multiply-adds into FMAs
    differently in them, a last-bit difference in a pair force after ~100 steps here;
    compiled without FMA, `XLA_FLAGS=--xla_cpu_max_isa=AVX`, they are bitwise equal.)
    On both contact paths."""
    (run_lean, carry_lean), _, _ = _gas(seed=3, mu=0.0, contact_kernel=path)
    (run_full, carry_full), _, _ = _gas(seed=3, mu=0.0, friction=True, contact_kernel=path)
    state = carry_lean.state
    assert state.xi.shape[1] == 0 and state.omega.shape[-1] == 0
    assert state.torque.shape[-1] == 0 and state.inertia.shape[-1] == 0
    assert carry_full.state.xi.shape[1] == 2
    _, lean = run_lean(carry_lean, 2000)
    _, full = run_full(carry_full, 2000)
    np.testing.assert_allclose(np.asarray(lean["pos"]), np.asarray(full["pos"]), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(lean["vel"]), np.asarray(full["vel"]), rtol=0,
                               atol=1e-12)
    np.testing.assert_array_equal(np.asarray(full["omega"]), 0.0)


@pytest.mark.heavy
def test_packing_sheared_in_float32_and_at_another_dt(small_sweep, dem_small_file):
    """A packing is a state: it may be sheared at another dt, or rounded to float32."""
    base = dict(SMALL, vw=[1.0], seeds=[0], packings=dem_small_file, duration=0.6, n_blocks=2)
    f64 = jshear.sweep("dem", **base)
    f32 = jshear.sweep("dem", **dict(base, dtype="float32"))
    fine = jshear.sweep("dem", **dict(base, dt=f64.params["dt"] / 2))
    assert f32.data["gap"].dtype == np.float32
    # The same packing: the gaps start equal (to float32 rounding) and stay close.
    np.testing.assert_allclose(f32.data["gap"][0, 0, 0], f64.data["gap"][0, 0, 0], rtol=1e-5)
    np.testing.assert_allclose(fine.data["gap"][0, 0, 0], f64.data["gap"][0, 0, 0], rtol=1e-4)


def test_fixed_walls_hold_the_gap(dem_small_file):
    """walls="fixed": volume-controlled shear after the pressure-controlled preparation;
    the gap keeps the prepared height exactly and the normal stress is measured."""
    kw = dict(SMALL, vw=[1.0], seeds=[0], packings=dem_small_file, duration=1.0, n_blocks=2)
    free = jshear.sweep("dem", **kw)
    fixed = jshear.sweep("dem", walls="fixed", **kw)
    gap = fixed.data["gap"][0, 0]
    assert np.all(gap == gap[0])
    # The prepared height: the top wall grains' z in the packing file's first frame.
    prepared = jshear.load(dem_small_file)
    top_z = prepared.frames["pos"][0, 0, 0][-1, 1]
    assert gap[0] == pytest.approx(top_z - prepared.params["z_bottom"], rel=1e-12)
    assert np.ptp(free.data["gap"][0, 0]) > 1e-3  # the pressure-controlled wall moves
    assert fixed.mean("normal_stress")[0] > 0
    with pytest.raises(ValueError, match="walls must be one of 'pressure', 'fixed'"):
        jshear.sweep("dem", walls="moving", **kw)


@pytest.mark.heavy
def test_frictionless_scene_state_and_packings(tmp_path):
    """A mu = 0 shear scene runs without friction state; friction=True carries it, from
    the same packing, to the same result (to rounding: XLA compiles the two programs'
    arithmetic differently, and a packing amplifies a last-bit difference)."""
    kw = dict(SMALL, vw=[1.0], seeds=[0], mu=0.0, duration=0.4, n_blocks=2, frames=True)
    lean = jshear.sweep("dem", out=tmp_path / "lean.h5", **kw)
    assert lean.frames["omega"].shape[-1] == 0
    assert np.all(lean.data["ekin_rot"] == 0)
    full = jshear.sweep("dem", friction=True, packings=tmp_path / "lean.h5", **kw)
    assert full.frames["omega"].shape[-1] == 60
    np.testing.assert_array_equal(full.frames["omega"], 0.0)
    np.testing.assert_allclose(lean.data["gap"], full.data["gap"], rtol=1e-9)
    np.testing.assert_allclose(lean.data["stress"], full.data["stress"], rtol=1e-6, atol=1e-9)


# --- Wall roughness: the mean spacing of the wall grains -------------------------------

@pytest.mark.heavy
def test_wall_spacing_sets_the_wall_grains():
    assert dem.DemParams(lx=20.0).n_wall == 19  # the default 1.05 d
    assert dem.DemParams(lx=20.0, n_grains=800, wall_spacing=1.25).n_wall == 16
    key = jax.random.PRNGKey(3)
    from jshear.dem import scene

    def wall_x(*args):
        with _x64.scope():  # the scene's function called directly, in float64
            return np.asarray(scene.wall_x(key, *args))
    default = wall_x(19, 20.0, jnp.float64)
    assert default.dtype == np.float64
    np.testing.assert_array_equal(wall_x(19, 20.0, jnp.float64, 1.05), default)
    for spacing in (0.8, 1.25, 1.6):
        n = dem.n_wall_grains(20.0, spacing)
        gaps = np.diff(np.sort(wall_x(n, 20.0, jnp.float64, spacing)))
        gaps = np.append(gaps, 20.0 - gaps.sum())  # the periodic gap
        assert abs(gaps.mean() - 20.0 / n) < 1e-12
        # Drawn in [2/3, 4/3] of the spacing, then rescaled by lx / (n spacing) ~ 1.
        scale = 20.0 / (n * spacing)
        assert gaps.min() > 2 / 3 * spacing * scale * 0.9 and gaps.max() < 4 / 3 * spacing * 1.1
        assert gaps.std() > 0.1 * spacing  # random, not a lattice


def test_wall_spacing_refused_where_grains_fit_through():
    with pytest.raises(ValueError, match=r"wall_spacing must be finite and in \[0.5, 1.65\]"):
        dem.DemParams(wall_spacing=1.7)
    # The bound follows the smallest bulk grain: 3/4 (1.4 + 1 - 0.4) = 1.5 at p = 0.4.
    with pytest.raises(ValueError, match=r"wall_spacing must be finite and in \[0.5, 1.5\]"):
        dem.DemParams(wall_spacing=1.6, polydispersity=0.4)


def test_files_from_before_wall_spacing_resume_at_the_default():
    import json
    from jshear.run import options
    small = {k: v for k, v in SMALL.items() if k != "progress"}
    program = options.build("dem", vw=[1.0], seeds=1, **small)
    old = program.identity()
    old = dict(old, config={k: v for k, v in old["config"].items() if k != "wall_spacing"})
    assert "wall_spacing" in program.identity()["config"]
    assert program.is_identity(json.dumps(old, sort_keys=True))
    rougher = options.build("dem", vw=[1.0], seeds=1, wall_spacing=1.25, **small)
    assert not rougher.is_identity(json.dumps(old, sort_keys=True))


# --- Defaults, and parameters that don't depend on the machine ------------------------

def test_system_config_defaults_are_those_of_dem_params():
    """A SystemConfig built bare has DemParams's defaults (neighbour slots, the bottom
    wall's height 2 + 2 r_w, skin, radii, ...), and so has free_grains: one value each."""
    derived = dem.DemParams().system()
    bare = dem.SystemConfig(n_grains=derived.n_grains, n_wall=derived.n_wall, lx=derived.lx,
                            box_z=derived.box_z, law=derived.law, dt=derived.dt)
    defaulted = sorted(dem.SystemConfig._field_defaults)
    assert {"max_neighbors", "z_bottom", "skin", "wall_radius"} <= set(defaulted)
    for name in defaulted:
        if name == "wall_mass":  # DemParams derives it from lx and the density
            continue
        assert getattr(bare, name) == getattr(derived, name), name
    assert derived.z_bottom == scene_geometry(dem.DemParams().scene())[1]
    assert derived.z_bottom == pytest.approx(2 + dem.DemParams().wall_grain_diameter)
    free = inspect.signature(dem.free_grains).parameters
    assert free["max_neighbors"].default == dem.DemParams().max_neighbors
    assert free["skin"].default == dem.DemParams().skin


def test_too_few_grains_refused_at_the_packing_fraction_of_the_profile():
    """The packing's height that n_grains must give (4 d) is estimated with the same
    packing fraction as the velocity profile's height (PACKED_FRACTION)."""
    lx, p = 10.0, 0.2
    height = lambda n: n * math.pi / 4 * (1 + p**2 / 3) / (lx * PACKED_FRACTION)  # noqa: E731
    least = math.ceil(4 * PACKED_FRACTION * lx / (math.pi / 4 * (1 + p**2 / 3)))
    assert height(least) >= 4 > height(least - 1)
    ok = dem.DemParams(n_grains=least, lx=lx, polydispersity=p, band_span=1.0)
    assert ok.profile_bins()[0] == round(height(least))
    with pytest.raises(ValueError, match=rf"the packing would be {height(least - 1):.2f} "
                                         rf"diameters high .*need n_grains >= {least}"):
        dem.DemParams(n_grains=least - 1, lx=lx, polydispersity=p, band_span=1.0)


_WITHOUT_KERNEL = """
import json, os, sys
import jshear
from jshear import dem, lammps as jl
from jshear.dem import kernel
path, out, kw = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
assert not kernel.available()
res = jshear.load(path)
frames = jl.frames_of(res)
params = dem.DemParams(contact_kernel="compiled")
try:
    jshear.sweep("dem", vw=[1.0], seeds=[0], packings=path, out=out, **kw)
except ValueError as err:
    refused = str(err)
else:
    refused = None
print(json.dumps(dict(kernel=res.params["contact_kernel"], frames=list(frames["pos"].shape),
                      params=params.contact_kernel, refused=refused,
                      wrote=os.path.exists(out))))
"""


@pytest.mark.heavy
@pytest.mark.skipif(not kernel.available(), reason="the compiled contact kernel is not built")
def test_a_compiled_run_reads_back_on_a_machine_without_the_kernel(dem_small_file, tmp_path):
    """Parameters are validated by value only: a file of a contact_kernel="compiled" run
    loads, gives its frames and its DemParams where the kernel can't load (a missing
    shared object), and a sweep asking for the compiled kernel there is refused before
    it writes anything, naming the parameter."""
    kw = dict(DEM_SMALL, duration=0.2, n_blocks=2, contact_kernel="compiled")
    path = tmp_path / "compiled.h5"
    jshear.sweep("dem", vw=[1.0], seeds=[0], packings=dem_small_file, frames=True, out=path,
                 **kw)
    env = dict(os.environ, JSHEAR_KERNEL_LIB=os.fspath(tmp_path / "nonexistent.so"))
    proc = subprocess.run([sys.executable, "-c", _WITHOUT_KERNEL, os.fspath(path),
                           os.fspath(tmp_path / "refused.h5"), json.dumps(kw)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["kernel"] == "compiled" and got["params"] == "compiled"
    assert got["frames"][1] == DEM_SMALL["n_grains"] + 2 * dem.n_wall_grains(DEM_SMALL["lx"])
    assert got["refused"] is not None and not got["wrote"]
    assert got["refused"].startswith("contact_kernel='compiled': the compiled contact kernel "
                                     "is unavailable (OSError"), got["refused"]


def test_free_grains_run_in_float64_and_leave_jax_as_it_was():
    """free_grains and its run_fn turn jax's 64-bit mode on for their own calls only."""
    (run, carry), _, _ = _gas(seed=5)
    _, traj = run(carry, 3)
    assert carry.state.pos.dtype == np.float64 and traj["pos"].dtype == np.float64
    assert jnp.ones(2).dtype == jnp.float32 and jnp.arange(3).dtype == jnp.int32
