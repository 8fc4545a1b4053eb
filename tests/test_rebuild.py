"""The compiled neighbour-list rebuild (jshear.dem.compiled_rebuild, csrc/dem_rebuild.cc)
against the JAX rebuild (jshear.dem.pairs.jax_rebuild), the reference: the whole carry
it makes, jax-md's candidate list included, integers equal and floats bit for bit, on
sheared packings of the small sweep, on random scenes between walls (float64 and
float32), and on adversarial ones: grains across the periodic x boundary and on cell
boundaries, pairs at the cutoff exactly, rows one slot short, a lattice whose pair list
overflows, a candidate list and a cell list too small. Then whole chunks of a sweep with
either rebuild, which must give the same records, and the paths around it (dispatch,
vmap, derivatives, fallback). The compiled cases skip where the handler is not built.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_md import dataclasses

from jshear import _x64, dem
from jshear import status as jstatus
from jshear.dem.contact import ContactLaw
from jshear.dem import kernel, compiled_rebuild, pairs, step
from jshear.dem.config import SystemConfig
from jshear.dem.state import DemCarry, DemState
from jshear.run.program import member_keys, member_params
from test_kernel import DEM_SCENE_SHORT, scene

def _compiled_ready() -> bool:
    return kernel.available() and compiled_rebuild.available()


needs_compiled = pytest.mark.skipif(
    not _compiled_ready(), reason="no compiled rebuild: "
    f"{kernel.unavailable_reason() or compiled_rebuild.unavailable_reason()}")


def _batch(states):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)


def carry_of(cfg, states, width):
    """A fresh batched list for `states` (`pairs.allocate`), not yet rebuilt."""
    return DemCarry(states, pairs.allocate(cfg, states, width))


def both(cfg, carry, width=None):
    """(compiled, JAX) rebuilds of `carry` into rows of `width` slots (None: the
    states'), each jitted on its own."""
    c = cfg._replace(contact_kernel="compiled")
    native = jax.jit(lambda x: pairs._compiled_rebuild(c, width, x))(carry)
    ref = jax.jit(lambda x: pairs.jax_rebuild(c, x, width))(carry)
    return native, ref


def assert_same(got, want):
    """Same pytree (static fields included), every leaf of the same dtype, shape and
    bytes (a float's sign of zero and NaN payload too)."""
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got),
                            jax.tree_util.tree_leaves(want)):
        a, b = np.asarray(a), np.asarray(b)
        name = jax.tree_util.keystr(path)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        if a.tobytes() != b.tobytes():
            np.testing.assert_array_equal(a, b, err_msg=name)
            raise AssertionError(f"{name}: equal values, different bits")


def overflowed(carry):
    return np.asarray(carry.state.status & jstatus.NEIGHBOR_OVERFLOW) != 0


def nbr_code(carry):
    return np.asarray(carry.contacts.candidates.error.code)


def rows_filled(carry):
    """Max row count and pairs listed per member (of a rebuild that fits)."""
    partner, nt = np.asarray(carry.state.partner), carry.contacts.candidates.idx.shape[-2]
    wn = partner.shape[-2] * partner.shape[-1]
    return (int(np.max(np.sum(partner < nt, axis=-2))),
            np.sum(np.asarray(carry.contacts.pair_slot) < wn, axis=-1))


# --- Sheared packings of the small sweep -------------------------------------------------

@pytest.fixture(scope="module")
def sheared(dem_small_file):
    """(cfg, carries): the small sweep's two packings at v_w = 1 and 10 (4 members), and
    the same after 300 and 1500 JAX steps of shear (the history of sticking and sliding
    contacts, the rows of a sheared packing)."""
    with _x64.scope():
        prog = dem.program(vw=[1.0, 10.0], seeds=[0, 1], n_blocks=1,
                           **dict(DEM_SCENE_SHORT, packings=dem_small_file))
        cfg = dem.DemParams(**dict(DEM_SCENE_SHORT, packings=str(dem_small_file))).system()
        carry = prog.init_fn(member_keys(prog), member_params(prog, jnp.float64), {})
        vw = jnp.repeat(jnp.array([1.0, 10.0]), 2)
        run = jax.jit(lambda c, n: step.batched_steps(cfg._replace(contact_kernel="jax"), c,
                                                      vw, 0.0, n, lambda s, o: ())[0],
                      static_argnums=1)
        after = run(carry, 300)
        carries = [carry, after, run(after, 1200)]
    return cfg, carries


@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("which", [0, 1, 2])
def test_sheared_packings(sheared, which):
    cfg, carries = sheared
    carry = carries[which]
    assert not overflowed(carry).any()
    native, ref = both(cfg, carry)
    assert_same(native, ref)
    assert not overflowed(ref).any()
    assert np.any(np.asarray(ref.state.xi) != 0)  # a history to move
    # The rows, as many slots again (and the history moved to the wider list).
    assert_same(*both(cfg, carry, 2 * carry.state.partner.shape[-2]))


@needs_compiled
@pytest.mark.usefixtures("x64")
def test_dispatch_takes_the_handler_on_the_compiled_path_only(sheared):
    cfg, carries = sheared

    def calls(path):
        jaxpr = jax.make_jaxpr(lambda c: pairs.rebuild(cfg._replace(contact_kernel=path), c))
        return compiled_rebuild.TARGET in str(jaxpr(carries[0]))
    assert calls("compiled") and not calls("jax")


# --- Random scenes between walls, and adversarial ones --------------------------------

def scene_batch(seeds, dtype="float64", friction=True, width=12):
    members = [scene(s, dtype=dtype, friction=friction, width=width) for s in seeds]
    return members[0][0], _batch([m[1] for m in members])


@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("friction", [True, False])
def test_random_scenes(dtype, friction):
    """Three members in one call (the loop over members in C++), rows as wide as the
    scenes' and twice as wide (the history moved between widths; narrower ones overflow:
    test_rows_one_slot_short_flagged_alike)."""
    cfg, states = scene_batch([0, 1, 2], dtype, friction)
    for width in (12, 24):
        native, ref = both(cfg, carry_of(cfg, states, width), width)
        assert_same(native, ref)
        assert not overflowed(ref).any()
        assert ref.state.partner.shape[-2] == width


def jaxmd_d2(cfg, a, b):
    """jax-md's periodic square distance (space.periodic, square_distance) in numpy."""
    side = np.array([cfg.lx, cfg.box_z])
    d = np.mod((np.asarray(a) - np.asarray(b)) + side * 0.5, side) - 0.5 * side
    return d[0] * d[0] + d[1] * d[1]


@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
def test_across_the_periodic_boundary_and_on_cell_boundaries():
    """The scenes shifted in x (wall grains with them) so that grains straddle x = 0 and
    lx; grains put at x = 0, just below lx and on the cell edges in x and z; pairs across
    the boundary within ulps of the cutoff (where the handler takes jax-md's metric
    itself: the cheap image can't tell); grains outside the box."""
    cfg, states = scene_batch([0, 1])
    lx, grid = cfg.lx, pairs.grid(cfg)
    cut, cut2 = pairs.cutoff(cfg), grid.cutoff_sq
    near = [(0.25 + 0.05 * k, 2.5 + 0.5 * k, e) for k, e in enumerate((-2, -1, 0, 1, 2))]
    x_far = [np.float64(x) - cut + lx + e * np.spacing(lx) for x, _, e in near]
    edges = [[0.0, 2.0], [np.nextafter(lx, 0.0), 4.0],
             [grid.cell_size[0], 2 * grid.cell_size[1]],
             [3 * grid.cell_size[0], 3 * grid.cell_size[1]]]
    for (x, z, _), xf in zip(near, x_far):
        edges += [[x, z], [xf, z]]
    # outside the box (an escaped grain, positions not wrapped): jax-md's cells and its
    # metric wrap them, the minimum image too
    edges += [[lx + 0.35, 2.2], [-0.15, 2.4], [2 * lx + 0.45, 2.6], [1.0, cfg.box_z + 2.0],
              [1.2, -0.5]]
    edges = np.array(edges)
    first = 10
    in_band = [abs(jaxmd_d2(cfg, edges[4 + 2 * k], edges[5 + 2 * k]) / cut2 - 1) < 1e-13
               for k in range(len(near))]
    assert sum(in_band) >= 3
    for shift in (0.0, 0.05, lx / 2, lx - 0.4, lx - 1e-9):
        pos = states.pos.at[..., 0].set(jnp.mod(states.pos[..., 0] + shift, lx))
        pos = pos.at[:, first:first + len(edges)].set(jnp.asarray(edges))
        shifted = dataclasses.replace(states, pos=pos,
                                      wall_offset=states.wall_offset + shift)
        native, ref = both(cfg, carry_of(cfg, shifted, 12))
        assert_same(native, ref)
    idx = np.asarray(ref.contacts.candidates.idx[0])
    for k in range(len(near)):  # the pairs at the cutoff: candidates as jax-md's metric says
        i, j = first + 4 + 2 * k, first + 5 + 2 * k
        assert (j in idx[i]) == (jaxmd_d2(cfg, edges[4 + 2 * k], edges[5 + 2 * k]) < cut2)


@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
def test_rows_one_slot_short_flagged_alike():
    """Rows exactly as wide as the fullest one (no overflow), and one slot narrower: the
    overflow flagged by both, with the same truncated rows."""
    cfg, states = scene_batch([0, 1])
    full, _ = rows_filled(both(cfg, carry_of(cfg, states, 16), 16)[1])
    native, ref = both(cfg, carry_of(cfg, states, full), full)
    assert_same(native, ref)
    assert not overflowed(ref).any()
    native, ref = both(cfg, carry_of(cfg, states, full - 1), full - 1)
    assert_same(native, ref)
    assert overflowed(ref).any() and not nbr_code(ref).any()  # the rows', not jax-md's


def lattice(width):
    """A triangular lattice of equal grains (d = 1) filling a periodic box, no walls: 6
    partners in every row, so that 3 n pairs exceed the pair list's 0.4 W n at W = 6."""
    nx, nz = 8, 10
    dz = math.sqrt(3) / 2
    x = (np.arange(nx)[None, :] + 0.5 * (np.arange(nz)[:, None] % 2)).ravel() + 0.1
    z = np.repeat(np.arange(nz) * dz, nx) + 0.1
    n = x.size
    law = ContactLaw(kn=2e5, kt=2e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.5)
    cfg = SystemConfig(n_grains=n, n_wall=0, lx=float(nx), box_z=float(nz * dz), law=law,
                       dt=1e-4, skin=0.3, max_neighbors=width, max_radius=0.6)
    f = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
    radius = np.full(n, 0.5)
    state = DemState(
        pos=f(np.stack([x, z], -1)), vel=f(np.zeros((n, 2))), omega=f(np.zeros(n)),
        force=f(np.zeros((n, 2))), torque=f(np.zeros(n)), radius=f(radius),
        mass=f(radius ** 2), inertia=f(0.5 * radius ** 4), wall_x0=f(np.zeros((2, 0))),
        wall_offset=f(np.zeros(2)), top_z=f(0.0), top_vz=f(0.0),
        wall_force=f(np.zeros((2, 2))), partner=jnp.full((width, n), n, jnp.int32),
        xi=f(np.zeros((2, pairs.pair_capacity(width, n)))), time=f(0.0),
        status=jnp.zeros((), jnp.int32))
    return cfg, _batch([state])


@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
def test_pair_list_overflow_flagged_alike():
    cfg, states = lattice(6)
    native, ref = both(cfg, carry_of(cfg, states, 6))
    assert_same(native, ref)
    full, listed = rows_filled(ref)
    assert full == 6 and overflowed(ref).all() and not nbr_code(ref).any()
    assert listed[0] == pairs.pair_capacity(6, cfg.n_grains)  # the list full
    cfg, states = lattice(8)  # room for every pair
    native, ref = both(cfg, carry_of(cfg, states, 8))
    assert_same(native, ref)
    assert not overflowed(ref).any() and rows_filled(ref)[1][0] == 3 * cfg.n_grains


@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
def test_candidate_and_cell_list_overflow_flagged_alike():
    """A jax-md candidate list of 6 slots (rows of the cutoff hold more): the same
    truncated lists and flags. A cell list of 2 slots a cell: flagged alike (where cells
    overflow jax-md's lists are not defined, so only the flags are compared)."""
    cfg, states = scene_batch([0, 1])
    carry = carry_of(cfg, states, 12)
    cand = carry.contacts.candidates
    small = dataclasses.replace(cand, max_occupancy=6, idx=cand.idx[..., :6])
    native, ref = both(cfg, DemCarry(states, dataclasses.replace(carry.contacts,
                                                                 candidates=small)))
    assert_same(native, ref)
    assert np.all(nbr_code(ref) == int(dem.pairs._PEC.NEIGHBOR_LIST_OVERFLOW))
    assert overflowed(ref).all()
    cells = dataclasses.replace(cand, cell_list_capacity=2)
    native, ref = both(cfg, DemCarry(states, dataclasses.replace(carry.contacts,
                                                                 candidates=cells)))
    cell_bit = int(dem.pairs._PEC.CELL_LIST_OVERFLOW)
    assert np.all(nbr_code(ref) & cell_bit)
    np.testing.assert_array_equal(nbr_code(native) & cell_bit, nbr_code(ref) & cell_bit)
    np.testing.assert_array_equal(native.state.status, ref.state.status)
    assert overflowed(ref).all()
    # an earlier list's flag is kept, as jax-md keeps it
    flagged = dataclasses.replace(cand, error=dataclasses.replace(
        cand.error, code=cand.error.code | jnp.uint8(1)))
    native, ref = both(cfg, DemCarry(states, dataclasses.replace(carry.contacts,
                                                                 candidates=flagged)))
    assert_same(native, ref)
    assert overflowed(ref).all()


@pytest.mark.heavy
def test_float32_without_x64():
    """float32 outside jax's 64-bit mode (jax-md then divides the positions by its cell
    size in float32)."""
    if not _compiled_ready():
        pytest.skip("no compiled rebuild")
    with _x64.scope(False):
        members = [scene(s, dtype="float32") for s in (0, 1)]
        cfg = members[0][0]._replace(skin=0.31)  # a list of its own, made here
        states = _batch([m[1] for m in members])
        native, ref = both(cfg, carry_of(cfg, states, 12))
        assert_same(native, ref)
        assert ref.state.xi.dtype == jnp.float32


# --- vmap, derivatives, fallback ------------------------------------------------------

@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
def test_under_vmap():
    """A vmap over batches of members (the handler's batch is then both axes)."""
    cfg, states = scene_batch([0, 1, 2, 3])
    carry = carry_of(cfg, states, 12)
    stacked = jax.tree_util.tree_map(lambda x: x.reshape((2, 2) + x.shape[1:]), carry)
    c = cfg._replace(contact_kernel="compiled")
    native = jax.jit(jax.vmap(lambda x: pairs.rebuild(c, x)))(stacked)
    ref = jax.jit(jax.vmap(lambda x: pairs.jax_rebuild(c, x)))(stacked)
    assert_same(native, ref)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((4,) + x.shape[2:]), native)
    assert_same(flat, both(cfg, carry)[1])


@needs_compiled
@pytest.mark.usefixtures("x64")
def test_derivatives_are_those_of_the_jax_rebuild():
    cfg, states = scene_batch([0])
    carry = carry_of(cfg, states, 12)

    def meff_and_xi(fn, mass, xi):
        c = DemCarry(dataclasses.replace(states, mass=mass, xi=xi), carry.contacts)
        out = fn(c)
        return out.contacts.pair_meff, out.state.xi
    c = cfg._replace(contact_kernel="compiled")
    primals = (states.mass, states.xi)
    tangents = (jnp.ones_like(states.mass), jnp.ones_like(states.xi))
    got = jax.jit(lambda p, t: jax.jvp(
        lambda m, x: meff_and_xi(lambda k: pairs.rebuild(c, k), m, x), p, t))(primals, tangents)
    want = jax.jit(lambda p, t: jax.jvp(
        lambda m, x: meff_and_xi(lambda k: pairs.jax_rebuild(c, k), m, x), p, t))(primals,
                                                                                   tangents)
    assert_same(got, want)
    assert np.any(np.asarray(got[1][0]) != 0)


@pytest.fixture
def no_handler(monkeypatch):
    """The compiled rebuild as if its shared object were missing."""
    kernel.available()  # the kernel itself loaded before (as in a session that used it)
    state = compiled_rebuild._HANDLER.state
    saved = dict(state)
    monkeypatch.setenv("JSHEAR_KERNEL_LIB", "/nonexistent/libjshear_missing.so")
    state.clear()
    yield
    state.clear()
    state.update(saved)


@pytest.mark.usefixtures("x64")
def test_fallback_to_the_jax_rebuild(no_handler):
    assert not compiled_rebuild.available()
    assert "OSError" in compiled_rebuild.unavailable_reason()
    cfg, states = scene_batch([0])
    carry = carry_of(cfg, states, 12)
    path = "compiled" if kernel.available() else "jax"
    c = cfg._replace(contact_kernel=path)
    assert compiled_rebuild.TARGET not in str(jax.make_jaxpr(lambda x: pairs.rebuild(c, x))(carry))
    assert_same(jax.jit(lambda x: pairs.rebuild(c, x))(carry),
                jax.jit(lambda x: pairs.jax_rebuild(c, x))(carry))


@needs_compiled
@pytest.mark.usefixtures("x64")
def test_switched_off():
    """`SystemConfig.compiled_rebuild=False`: the JAX rebuild, where the compiled one
    would run."""
    cfg, states = scene_batch([0])
    c = cfg._replace(contact_kernel="compiled")
    carry = carry_of(c, states, 12)
    for on in (True, False):
        text = str(jax.make_jaxpr(lambda x: pairs.rebuild(c._replace(compiled_rebuild=on),
                                                          x))(carry))
        assert (compiled_rebuild.TARGET in text) == on


# --- Whole chunks of a sweep -------------------------------------------------------------

@pytest.mark.heavy
@needs_compiled
@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("vw", [1.0, 10.0])
def test_sweep_chunk_same_records_with_either_rebuild(dem_small_file, vw):
    """Ten record intervals of the sweep (its record function, every default record) on
    the compiled path, rebuilt by the handler or by JAX: the same records and carry, bit
    for bit. (The JAX rebuild: the program made with `_compiled_rebuild=False`.)"""
    prog = dem.program(vw=[vw], seeds=[0, 1], n_blocks=1, contact_kernel="compiled",
                       **dict(DEM_SCENE_SHORT, packings=dem_small_file))
    carry = prog.init_fn(member_keys(prog), member_params(prog, jnp.float64), {})
    vws = jnp.full((2,), vw)

    def chunk(compiled):
        p = dem.program(vw=[vw], seeds=[0, 1], n_blocks=1, contact_kernel="compiled",
                        _compiled_rebuild=compiled,
                        **dict(DEM_SCENE_SHORT, packings=dem_small_file))
        return jax.jit(lambda c: jax.lax.scan(lambda c, _: p.record_fn(c, vws), c,
                                              length=10))(carry)
    native = chunk(True)
    ref = chunk(False)
    assert_same(native, ref)
    end = ref[0]
    assert not overflowed(end).any()
    moved = np.asarray(end.contacts.candidates.reference_position
                       != carry.contacts.candidates.reference_position)
    assert moved.any()  # rebuilt in the chunk
    assert np.std(np.asarray(ref[1]["stress"])) > 0  # it sheared
