"""The compiled contact kernel (jshear.dem.kernel) against the pure-JAX contact step.

Random contact configurations: bulk grains between two walls of grains, rows of every
partner within reach (sorted, padded), the pair list as `jshear.dem.pairs` makes it,
random velocities, spins and histories (so that pairs stick, slide, separate, and some
overlap too much), pairs listed but not touching, padding pairs and slots. Then whole
runs on the kernel path against the JAX path, and the fallback where it is unavailable.
The compiled cases skip where the shared object is not built.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_md import dataclasses

from jshear import _x64
import jshear
from jshear import dem
from jshear.dem import contact
from jshear.dem import kernel, step
from jshear.dem.config import SystemConfig
from jshear.dem.pairs import Lists, pair_capacity, pair_grains, pair_lists, pair_meff
from jshear.dem.state import DemState

needs_kernel = pytest.mark.skipif(not kernel.available(),
                                  reason=f"no contact kernel: {kernel.unavailable_reason()}")

@pytest.fixture(autouse=True)
def x64_mode():
    """jax's 64-bit mode for every test here: they build float64 states and call the
    steps directly, outside jshear's own scoped entry points."""
    with _x64.scope():
        yield


MAX_OVERLAP = 0.7  # deeper than any random pair's overlap (one is made deeper: excess)
LAW = contact.ContactLaw(kn=2.0e5, kt=2.0e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.5)
RTOL = {"float64": 1e-12, "float32": 2e-5}


def scene(seed, n=60, nw=8, lx=8.0, width=12, dtype="float64", friction=True, excess=False):
    """(cfg, state, vw, lists) of one member between walls, made with numpy."""
    rng = np.random.default_rng(seed)
    nt = n + 2 * nw
    z_bottom, top_z, wall_r, skin = 1.0, 7.0, 0.5, 0.3
    radius = rng.uniform(0.4, 0.6, n)
    xb, zb = [], []  # no overlap deeper than 0.4 (r_i + r_j) between bulk grains
    while len(xb) < n:
        k = len(xb)
        px, pz = rng.uniform(0, lx), rng.uniform(z_bottom + 0.45, top_z - 0.45)
        ddx = px - np.array(xb[:k])
        ddx -= lx * np.round(ddx / lx)
        if np.all(np.hypot(ddx, pz - np.array(zb[:k])) > 0.6 * (radius[k] + radius[:k])):
            xb.append(px)
            zb.append(pz)
    xb, zb = np.array(xb), np.array(zb)
    if excess:  # one deep overlap
        xb[1], zb[1] = xb[0] + 0.02, zb[0]
    wall_x0 = np.stack([(np.arange(nw) + 0.3) * lx / nw, (np.arange(nw) + 0.7) * lx / nw])
    x = np.concatenate([xb, wall_x0[0], wall_x0[1]])
    z = np.concatenate([zb, np.full(nw, z_bottom), np.full(nw, top_z)])
    radius_all = np.concatenate([radius, np.full(2 * nw, wall_r)])

    def dist(i, j):
        dx = x[i] - x[j]
        dx -= lx * np.round(dx / lx)
        return np.hypot(dx, z[i] - z[j])
    partner = np.full((width, n), nt, np.int64)
    for i in range(n):
        near = sorted(j for j in range(nt)
                      if j != i and dist(i, j) < radius_all[i] + radius_all[j] + skin)[:width]
        partner[:len(near), i] = near
    for s in range(width):  # symmetric rows for bulk pairs
        for i in range(n):
            j = partner[s, i]
            if j < n and i not in partner[:, j]:
                partner[s, i] = nt
    partner = np.sort(partner, axis=0)
    vel = rng.normal(0, 1, (n, 2)) * rng.choice([0.01, 1.0, 30.0], n)[:, None]
    n_rot = n if friction else 0
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    mass = radius ** 2
    cfg = SystemConfig(n_grains=n, n_wall=nw, lx=lx, box_z=20.0, law=LAW, dt=1e-4,
                       wall_radius=wall_r, z_bottom=z_bottom, skin=skin, max_neighbors=width,
                       max_overlap=MAX_OVERLAP, max_radius=0.6, dtype=dtype, friction=friction)
    cap = pair_capacity(width, n)
    state = DemState(
        pos=f(np.stack([xb, zb], -1)), vel=f(vel), omega=f(rng.normal(0, 3, n_rot)),
        force=f(np.zeros((n, 2))), torque=f(np.zeros(n_rot)), radius=f(radius), mass=f(mass),
        inertia=f(0.5 * mass * radius ** 2)[:n_rot], wall_x0=f(wall_x0),
        wall_offset=f(np.zeros(2)), top_z=f(top_z), top_vz=f(0.3),
        wall_force=f(np.zeros((2, 2))), partner=jnp.asarray(partner, jnp.int32),
        xi=f(np.zeros((2 if friction else 0, cap))), time=f(0.0),
        status=jnp.zeros((), jnp.int32))
    pair_slot, slot_pair, fits = pair_lists(cfg, state.partner)
    assert bool(fits)
    valid, i, j = pair_grains(cfg, state.partner, pair_slot)
    meff = jnp.where(valid, pair_meff(cfg, state, i, j), 0.0)
    if friction:
        xi = rng.normal(0, 1, (2, cap)) * rng.choice([0.0, 1e-5, 1e-3, 0.05, 1.0], cap)
        state = dataclasses.replace(state, xi=jnp.where(valid, f(xi), 0.0))
    lists = Lists(None, pair_slot, slot_pair, i, j, meff)
    return cfg, state, f(1.0), lists


def run_both(cfg, *args, vmap=False, vmap_method="broadcast_all"):
    ref = lambda *a: step.jax_contact_step(cfg, *a)  # noqa: E731
    ker = lambda *a: step.compiled_contact_step(cfg, *a, vmap_method=vmap_method)  # noqa: E731
    if vmap:
        ref, ker = jax.vmap(ref), jax.vmap(ker)
    return jax.jit(ker)(*args), jax.jit(ref)(*args)


def check(outs, refs, dtype):
    """force, torque, wall_force, xi: relative to each output's largest value (sums of
    forces cancel); the excess-overlap flag exactly."""
    for name, got, want in zip(("force", "torque", "wall_force", "xi"), outs[:4], refs[:4]):
        got, want = np.asarray(got), np.asarray(want)
        assert got.shape == want.shape and got.dtype == want.dtype == np.dtype(dtype), name
        scale = max(float(np.max(np.abs(want), initial=0.0)), 1e-300)
        np.testing.assert_allclose(got, want, rtol=0, atol=RTOL[dtype] * scale, err_msg=name)
    np.testing.assert_array_equal(np.asarray(outs[4]), np.asarray(refs[4]))


def regimes(cfg, state, vw, lists):
    """The pairs of each kind in a configuration, as masks `[P]` (from the JAX law's
    overlaps and forces): touching, separated (listed, not touching), padding, touching
    a wall grain, sliding (|F_t| at the Coulomb cap mu |F_n|), sticking (below it)."""
    tables = step.partner_tables(cfg, state, vw)
    valid = lists.pair_slot < state.partner.shape[0] * cfg.n_grains
    fx, fz, lever, _, _, overlap, fn = step.pair_terms(
        cfg, state, lists.pair_i, lists.pair_j, valid, tables, state.xi[0], state.xi[1],
        lists.pair_meff)
    touching = np.asarray(overlap > 0)
    ft, cap = np.abs(np.asarray(lever)), LAW.mu * np.abs(np.asarray(fn))  # |n x F_t| = |F_t|
    valid = np.asarray(valid)
    return dict(touching=touching, separated=valid & ~touching, padding=~valid,
                wall=touching & (np.asarray(lists.pair_j) >= cfg.n_grains),
                sliding=touching & (ft >= cap * (1 - 1e-9)),
                sticking=touching & (ft < cap * (1 - 1e-6)))


@pytest.mark.heavy
@needs_kernel
@pytest.mark.parametrize("friction", [True, False])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_matches_jax(friction, dtype, seed):
    cfg, state, vw, lists = scene(seed, dtype=dtype, friction=friction, excess=seed == 1)
    outs, refs = run_both(cfg, state, vw, lists)
    check(outs, refs, dtype)
    assert bool(refs[4]) == (seed == 1)
    if not friction:  # no history, no rotation: the state's empty arrays pass through
        assert outs[3].shape == (0, lists.pair_i.shape[0]) and outs[1].shape == (0,)


@needs_kernel
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_history_in_every_regime(seed):
    """The kernel's new history, pair by pair, in each regime of the contact law, each
    one populated (sticking, sliding at the Coulomb cap, against wall grains, listed but
    apart, padding): the JAX step's to rounding; exactly zero where the grains don't
    touch (the law resets it; the scene gave those pairs a history)."""
    cfg, state, vw, lists = scene(seed, excess=seed == 1)
    masks = regimes(cfg, state, vw, lists)
    outs, refs = run_both(cfg, state, vw, lists)
    got, want, before = np.asarray(outs[3]), np.asarray(refs[3]), np.asarray(state.xi)
    scale = np.max(np.abs(want))
    for name, mask in masks.items():
        assert mask.sum() > 3, (name, {k: int(m.sum()) for k, m in masks.items()})
        np.testing.assert_allclose(got[:, mask], want[:, mask], rtol=0,
                                   atol=RTOL["float64"] * scale, err_msg=name)
    assert np.all(got[:, masks["separated"] | masks["padding"]] == 0)
    assert np.count_nonzero(before[:, masks["separated"]]) > 3


def _batch(members):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *members)


@pytest.mark.heavy
@needs_kernel
@pytest.mark.parametrize("friction", [True, False])
@pytest.mark.parametrize("vmap_method", ["broadcast_all", "sequential"])
def test_kernel_under_vmap_scan_and_map(friction, vmap_method):
    """A batch of 3 members under vmap (both vmap methods; one operand unbatched), a
    scan carrying the history, and lax.map over the members."""
    members = [scene(seed, friction=friction) for seed in range(3)]
    cfg = members[0][0]
    states, vws, lists = _batch([m[1] for m in members]), _batch([m[2] for m in members]), \
        _batch([m[3] for m in members])
    outs, refs = run_both(cfg, states, vws, lists, vmap=True, vmap_method=vmap_method)
    check(outs, refs, "float64")
    one_vw = jnp.asarray(1.0)
    ker = jax.vmap(lambda s, l: step.compiled_contact_step(cfg, s, one_vw, l,
                                                           vmap_method=vmap_method))
    ref = jax.vmap(lambda s, l: step.jax_contact_step(cfg, s, one_vw, l))
    check(jax.jit(ker)(states, lists), jax.jit(ref)(states, lists), "float64")
    if not friction:
        return

    def scanned(fn):
        def body(xi, _):
            out = fn(dataclasses.replace(states, xi=xi), lists)
            return out[3], out[0]
        return jax.jit(lambda: jax.lax.scan(body, states.xi, None, length=5))()
    (xi_k, f_k), (xi_r, f_r) = scanned(ker), scanned(ref)
    check((f_k, xi_k, xi_k, xi_k, True), (f_r, xi_r, xi_r, xi_r, True), "float64")
    mapped = jax.jit(lambda: jax.lax.map(
        lambda a: step.compiled_contact_step(cfg, a[0], one_vw, a[1])[0], (states, lists)))()
    np.testing.assert_allclose(mapped, refs[0], rtol=0, atol=1e-12 * np.max(np.abs(refs[0])))


@needs_kernel
def test_derivatives_are_those_of_the_jax_step():
    """The kernel has no derivative rules: its path differentiates the pure-JAX step."""
    cfg, state, vw, lists = scene(0)

    def energy(pos, path):
        c = cfg._replace(contact_kernel=path)
        force = step.contact_step(c, dataclasses.replace(state, pos=pos), vw, lists)[0]
        return jnp.sum(force * force)
    g_ker = jax.jit(jax.grad(lambda p: energy(p, "compiled")))(state.pos)
    g_jax = jax.jit(jax.grad(lambda p: energy(p, "jax")))(state.pos)
    np.testing.assert_array_equal(g_ker, g_jax)


# --- Whole runs on the kernel path -------------------------------------------------

@pytest.mark.heavy
@needs_kernel
def test_scene_trajectory_matches_jax(dem_small_file):
    """2000 steps of the sheared 60-grain scene (walls, friction, rebuilds): the kernel
    path against the JAX path, to rounding (chaos grows the last-bit differences of the
    forces; measured ~1e-11 here), and the same wall stress."""
    prog = dem.program(vw=[1.0], seeds=[0], n_blocks=1,
                       **dict(DEM_SCENE_SHORT, packings=dem_small_file))
    cfg = dem.DemParams(**dict(DEM_SCENE_SHORT, packings=str(dem_small_file))).system()
    from jshear.run.program import member_keys, member_params
    carry = prog.init_fn(member_keys(prog), member_params(prog, jnp.float64), {})
    vw = jnp.full((1,), 1.0)

    def run(path):
        c = cfg._replace(contact_kernel=path)
        return jax.jit(lambda carry: step.batched_steps(
            c, carry, vw, 0.0, 2000, lambda s, o: (s.pos, o["stress"])))(carry)
    (_, (pos_k, stress_k)), (_, (pos_j, stress_j)) = run("compiled"), run("jax")
    np.testing.assert_allclose(pos_k, pos_j, rtol=0, atol=1e-9)
    np.testing.assert_allclose(stress_k, stress_j, rtol=0, atol=1e-8)
    assert np.std(np.asarray(stress_j)) > 0.01  # it sheared


DEM_SCENE_SHORT = dict(n_grains=60, lx=8.0, packing_start=0.45, relax_ekin=1e-6,
                       duration=1.0, sample_every=0.1)


# --- The choice of path and the fallback ----------------------------------------------

def test_contact_kernel_parameter_checked():
    with pytest.raises(ValueError, match="contact_kernel must be one of 'auto', 'compiled', "
                                         "'jax'; got 'fast'"):
        dem.DemParams(contact_kernel="fast")
    assert dem.DemParams(contact_kernel="jax").system().contact_kernel == "jax"


@pytest.mark.heavy
@needs_kernel
def test_choice_stored_in_the_result(dem_small_file):
    kw = dict(DEM_SCENE_SHORT, vw=[1.0], seeds=[0], packings=dem_small_file, duration=0.2,
              n_blocks=1, progress=False)
    jax_run = jshear.sweep("dem", contact_kernel="jax", **kw)
    ker_run = jshear.sweep("dem", contact_kernel="compiled", **kw)
    assert jax_run.params["contact_kernel"] == "jax"
    assert ker_run.params["contact_kernel"] == "compiled"
    assert jshear.sweep("dem", **kw).params["contact_kernel"] == "auto"  # stored as asked
    np.testing.assert_allclose(ker_run.data["gap"], jax_run.data["gap"], rtol=1e-10)


@pytest.fixture
def unavailable(monkeypatch):
    """The kernel as if its shared object failed to load (a missing file)."""
    saved = dict(kernel._state)
    monkeypatch.setenv("JSHEAR_KERNEL_LIB", "/nonexistent/libjshear_missing.so")
    kernel._state.clear()
    yield
    kernel._state.clear()
    kernel._state.update(saved)


def _two_grains(contact_kernel):
    law = contact.ContactLaw(1e4, 2 / 7 * 1e4, 50.0, 25.0, 0.3)
    return dem.free_grains([[4.0, 5.0], [5.0, 5.0]], [[0.5, 0.0], [-0.5, 0.0]], [0.5, 0.5],
                           law=law, dt=1e-3, box=(20.0, 20.0), contact_kernel=contact_kernel)


@pytest.mark.heavy
def test_fallback_to_jax_with_one_warning(unavailable):
    assert not kernel.available()
    assert "OSError" in kernel.unavailable_reason()
    with pytest.warns(RuntimeWarning, match="compiled DEM contact kernel is unavailable"
                                            ".*running the pure-JAX contact step"):
        run, carry = _two_grains("auto")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        run, carry = _two_grains("auto")  # once per process
        _, traj = run(carry, 50)
        run, carry = _two_grains("jax")
        _, ref = run(carry, 50)
    np.testing.assert_array_equal(traj["pos"], ref["pos"])
    # The parameters' validation does not depend on the machine (a file of a kernel run
    # reads anywhere); where a sweep of them would run, "compiled" is refused.
    assert dem.DemParams(contact_kernel="compiled").contact_kernel == "compiled"
    with pytest.raises(ValueError, match="contact_kernel='compiled': the compiled contact "
                                         "kernel is unavailable \\(OSError"):
        dem.program(vw=[1.0], seeds=1, n_blocks=1, contact_kernel="compiled", **DEM_SCENE_SHORT)
    with pytest.raises(ValueError, match="contact_kernel='compiled'"):
        _two_grains("compiled")


def test_compiled_refused_off_the_cpu():
    if not kernel.available():
        pytest.skip("no contact kernel")
    with pytest.raises(ValueError, match="runs on the CPU only, the default backend is 'gpu'"):
        kernel.check_compiled(backend="gpu")
