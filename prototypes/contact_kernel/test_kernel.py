"""The compiled contact kernel (jshear.kernel) against the pure-JAX law and row sums.

Random contact configurations: bulk grains between two walls of grains, rows of every
partner within reach (sorted, padded), the pair list in slot order as jshear.dem lists it,
random velocities, spins and histories (so that pairs stick, slide, separate, and some
overlap too much), some pairs valid but not touching, padding pairs and slots.
"""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jshear import kernel
from jshear.contact import ContactLaw, pair_force
from jshear.dem import _padded, _row_sum

pytestmark = pytest.mark.skipif(not kernel.available(),
                                reason=f"no contact kernel: {kernel.unavailable_reason()}")

MAX_OVERLAP = 0.7  # deeper than any random pair's overlap
LAW = ContactLaw(kn=2.0e5, kt=2.0e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.5)


def configuration(seed, n=60, nw=8, lx=8.0, width=12, dtype="float64", excess=False):
    """One member's tables, pair list and rows (numpy)."""
    rng = np.random.default_rng(seed)
    n_total = n + 2 * nw
    z_bottom, top_z, wall_r = 1.0, 7.0, 0.5
    box = (lx, 20.0)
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
    x = np.concatenate([xb, (np.arange(nw) + 0.3) * lx / nw, (np.arange(nw) + 0.7) * lx / nw])
    z = np.concatenate([zb, np.full(nw, z_bottom), np.full(nw, top_z)])
    radius_all = np.concatenate([radius, np.full(2 * nw, wall_r)])
    vel_scale = rng.choice([0.01, 1.0, 30.0], n_total)
    vx, vz = rng.normal(0, 1, (2, n_total)) * vel_scale
    vx[n:n + nw], vz[n:n + nw] = 1.0, 0.0
    vx[n + nw:], vz[n + nw:] = -1.0, 0.3
    omega = np.concatenate([rng.normal(0, 3, n), np.zeros(2 * nw)])
    if excess:  # one deep overlap
        x[1], z[1] = x[0] + 0.02, z[0]
    mass = radius ** 2
    skin = 0.3

    def dist(i, j):
        dx = x[i] - x[j]
        dx -= lx * np.round(dx / lx)
        return np.hypot(dx, z[i] - z[j])
    partner = np.full((width, n), n_total, np.int64)
    for i in range(n):
        near = [j for j in range(n_total)
                if j != i and dist(i, j) < radius_all[i] + radius_all[j] + skin]
        near = sorted(near)[:width]
        partner[:len(near), i] = near
    # keep the rows symmetric for bulk pairs (a pair cut from one row is cut from both)
    for s in range(width):
        for i in range(n):
            j = partner[s, i]
            if j < n and i not in partner[:, j]:
                partner[s, i] = n_total
    partner = np.sort(partner, axis=0)
    cap = int(np.ceil(0.4 * width * n)) + 5
    pair_slot = np.full(cap, width * n, np.int64)
    pair_i = np.zeros(cap, np.int64)
    pair_j = np.zeros(cap, np.int64)
    rank = np.full((width, n), cap, np.int64)
    k = 0
    for s in range(width):
        for i in range(n):
            j = partner[s, i]
            if i < j < n_total:
                pair_slot[k], pair_i[k], pair_j[k], rank[s, i] = s * n + i, i, j, k
                k += 1
    slot_pair = rank.copy()
    for s in range(width):
        for i in range(n):
            j = partner[s, i]
            if j < i:
                (s2,) = np.nonzero(partner[:, j] == i)[0]
                slot_pair[s, i] = rank[s2, j]
    inv_m = np.concatenate([1 / mass, np.zeros(2 * nw)])
    meff = np.where(pair_slot < width * n, 1 / (1 / mass[pair_i] + inv_m[pair_j]), 0.0)
    xi = rng.normal(0, 1, (2, cap)) * rng.choice([0.0, 1e-5, 1e-3, 0.05, 1.0], cap)
    xi[:, pair_slot >= width * n] = 0.0
    f = lambda a: np.asarray(a, dtype)  # noqa: E731
    i32 = lambda a: np.asarray(a, np.int32)  # noqa: E731
    tables = tuple(f(a) for a in (x, z, vx, vz, radius_all, omega))
    pairs = (i32(pair_i), i32(pair_j), f(meff), i32(pair_slot), f(xi))
    rows = (i32(partner), i32(slot_pair))
    return dict(box=box, n=n, n_wall=nw), tables, pairs, rows


def reference(law, dt, box, n, n_wall, max_overlap, friction, tables, pairs, rows):
    """The pure-JAX contact part of dem.forces() (without drag), walls summed per grain in
    slot order then over the grains in index order."""
    x, z, vx, vz, radius, omega = tables
    pair_i, pair_j, meff, pair_slot, xi = pairs
    partner, slot_pair = rows
    width = partner.shape[0]
    n_total = n + 2 * n_wall
    valid = pair_slot < width * n
    i, j = pair_i, pair_j
    dx, dz = x[i] - x[j], z[i] - z[j]
    dx = dx - box[0] * jnp.round(dx / box[0])
    dz = dz - box[1] * jnp.round(dz / box[1])
    fx, fz, lever, xi_x, xi_z, overlap, _ = pair_force(
        law, dx, dz, vx[i] - vx[j], vz[i] - vz[j], omega[i] if friction else None,
        omega[j] if friction else None, radius[i], radius[j], meff,
        xi[0] if friction else None, xi[1] if friction else None, dt, valid,
        friction=friction)

    def per_slot(a):
        return _padded(a)[slot_pair]
    sign = jnp.where(partner > jnp.arange(n), 1.0, -1.0).astype(x.dtype)
    sfx, sfz = sign * per_slot(fx), sign * per_slot(fz)
    force = jnp.stack([_row_sum(sfx), _row_sum(sfz)], axis=-1)
    torque = -radius[:n] * _row_sum(per_slot(lever)) if friction else None
    new_xi = jnp.stack([xi_x, xi_z]) if friction else None
    walls = []
    for lo, hi in ((n, n + n_wall), (n + n_wall, n_total)):
        on = (partner >= lo) & (partner < hi)
        per_grain = jnp.stack([_row_sum(jnp.where(on, sfx, 0.0)),
                               _row_sum(jnp.where(on, sfz, 0.0))], -1)   # [n, 2]
        total = jax.lax.scan(lambda c, v: (c + v, None), jnp.zeros(2, x.dtype), per_grain)[0]
        walls.append(-total)
    return force, torque, new_xi, jnp.stack(walls), jnp.any(overlap > max_overlap)


def call_kernel(law, dt, box, n, n_wall, max_overlap, friction, tables, pairs, rows):
    return kernel.contact_forces(law, dt, box, n, n_wall, max_overlap, friction,
                                 *tables, *pairs, *rows)


def assert_close(got, want, rtol, scale=None):
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape and got.dtype == want.dtype
    scale = np.max(np.abs(want)) if scale is None else scale
    np.testing.assert_allclose(got, want, rtol=0, atol=rtol * max(scale, 1e-300))


def check(outs, refs, rtol):
    names = ("force", "torque", "xi", "wall_force")
    for name, got, want in zip(names, outs[:4], refs[:4]):
        if want is None:
            assert got is None, name
            continue
        # relative to each output's scale (a sum of forces cancels)
        assert_close(got, want, rtol)
    np.testing.assert_array_equal(np.asarray(outs[4]), np.asarray(refs[4]))


def describe(cfg, tables, pairs, rows, friction=True):
    """Counts of the regimes the configuration covers (guards the test's coverage)."""
    ref = jax.jit(reference, static_argnums=(0, 1, 2, 3, 4, 5, 6))
    x, z, vx, vz, radius, omega = tables
    pair_i, pair_j, meff, pair_slot, xi = pairs
    width = rows[0].shape[0]
    valid = pair_slot < width * cfg["n"]
    dx = x[pair_i] - x[pair_j]
    dx -= cfg["box"][0] * np.round(dx / cfg["box"][0])
    touching = valid & (dx ** 2 + (z[pair_i] - z[pair_j]) ** 2
                        < (radius[pair_i] + radius[pair_j]) ** 2)
    _, _, new_xi, _, _ = ref(LAW, 1e-4, cfg["box"], cfg["n"], cfg["n_wall"], MAX_OVERLAP, True,
                             tables, pairs, rows)
    return dict(touching=int(touching.sum()), separated=int((valid & ~touching).sum()),
                padding=int((~valid).sum()), wall=int((touching & (pair_j >= cfg["n"])).sum()))


@pytest.mark.parametrize("friction", [True, False])
@pytest.mark.parametrize("dtype,rtol", [("float64", 1e-12), ("float32", 2e-5)])
@pytest.mark.parametrize("seed", [0, 1])
def test_kernel_matches_jax(friction, dtype, rtol, seed):
    cfg, tables, pairs, rows = configuration(seed, dtype=dtype, excess=seed == 1)
    cov = describe(cfg, *(tuple(np.asarray(a, np.float64) if a.dtype.kind == "f" else a
                                for a in group) for group in (tables, pairs, rows)))
    assert min(cov.values()) > 5, cov
    static = (LAW, 1e-4, cfg["box"], cfg["n"], cfg["n_wall"], MAX_OVERLAP, friction)
    refs = jax.jit(reference, static_argnums=range(7))(*static, tables, pairs, rows)
    outs = jax.jit(call_kernel, static_argnums=range(7))(*static, tables, pairs, rows)
    check(outs, refs, rtol)
    assert bool(refs[4]) == (seed == 1)


def test_kernel_sliding_and_sticking_covered():
    """The friction regimes: some touching pairs slide (history rescaled), some stick."""
    cfg, tables, pairs, rows = configuration(0)
    x, z, vx, vz, radius, omega = (jnp.asarray(a) for a in tables)
    pair_i, pair_j, meff, pair_slot, xi = (jnp.asarray(a) for a in pairs)
    valid = pair_slot < rows[0].shape[0] * cfg["n"]
    dx = x[pair_i] - x[pair_j]
    dx = dx - cfg["box"][0] * jnp.round(dx / cfg["box"][0])
    fx, fz, lever, xi_x, xi_z, overlap, fn = pair_force(
        LAW, dx, z[pair_i] - z[pair_j], vx[pair_i] - vx[pair_j], vz[pair_i] - vz[pair_j],
        omega[pair_i], omega[pair_j], radius[pair_i], radius[pair_j], meff, xi[0], xi[1],
        1e-4, valid)
    touching = overlap > 0
    ft = jnp.abs(lever)  # |n x F_t| = |F_t|: F_t is tangential
    sliding = touching & (ft >= LAW.mu * jnp.abs(fn) * (1 - 1e-9))
    sticking = touching & (ft < LAW.mu * jnp.abs(fn) * (1 - 1e-6))
    assert int(sliding.sum()) > 3 and int(sticking.sum()) > 3, (int(sliding.sum()),
                                                                int(sticking.sum()))


@pytest.mark.parametrize("friction", [True, False])
@pytest.mark.parametrize("vmap_method", ["broadcast_all", "sequential"])
def test_kernel_vmap_scan(friction, vmap_method):
    """A batch of 3 members under vmap, and a scan of kernel calls, as the JAX code."""
    members = [configuration(seed) for seed in range(3)]
    cfg = members[0][0]
    stack = lambda k: tuple(np.stack([m[k][a] for m in members])  # noqa: E731
                            for a in range(len(members[0][k])))
    tables, pairs, rows = stack(1), stack(2), stack(3)
    static = (LAW, 1e-4, cfg["box"], cfg["n"], cfg["n_wall"], MAX_OVERLAP, friction)

    def ker(t, p, r):
        return kernel.contact_forces(*static, *t, *p, *r, vmap_method=vmap_method)
    refs = jax.jit(jax.vmap(lambda t, p, r: reference(*static, t, p, r)))(tables, pairs, rows)
    outs = jax.jit(jax.vmap(ker))(tables, pairs, rows)
    check(outs, refs, 1e-12)
    # one member unbatched in a vmap (in_axes None): broadcast to the batch
    outs_b = jax.jit(jax.vmap(ker, in_axes=(0, None, None)))(
        tables, tuple(a[0] for a in pairs), tuple(a[0] for a in rows))
    refs_b = jax.jit(jax.vmap(lambda t, p, r: reference(*static, t, p, r),
                              in_axes=(0, None, None)))(
        tables, tuple(a[0] for a in pairs), tuple(a[0] for a in rows))
    check(outs_b, refs_b, 1e-12)

    if friction:  # a scan carrying the history; and lax.map
        def body(ref):
            def step(xi, _):
                p = pairs[:4] + (xi,)
                out = (jax.vmap(lambda t, p, r: reference(*static, t, p, r))
                       if ref else jax.vmap(ker))(tables, p, rows)
                return out[2], out[0]
            return jax.jit(lambda: jax.lax.scan(step, pairs[4], None, length=5))()
        (xi_k, f_k), (xi_r, f_r) = body(False), body(True)
        assert_close(xi_k, xi_r, 1e-12)
        assert_close(f_k, f_r, 1e-12)
        mapped = jax.jit(lambda: jax.lax.map(lambda a: ker(*a)[0], (tables, pairs, rows)))()
        assert_close(mapped, refs[0], 1e-12)


def test_available_reason_and_bad_library(monkeypatch):
    assert kernel.available() and kernel.unavailable_reason() is None
    saved = dict(kernel._state)
    try:
        kernel._state.clear()
        monkeypatch.setenv("JSHEAR_KERNEL_LIB", "/nonexistent/libnothing.so")
        assert not kernel.available()
        assert "OSError" in kernel.unavailable_reason()
    finally:
        kernel._state.clear()
        kernel._state.update(saved)
