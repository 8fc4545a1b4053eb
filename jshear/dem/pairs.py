"""Neighbour rows, the pair list, the history's remap, and capacity growth.

jax-md's `partition.neighbor_list` (Dense, cell list) over bulk and wall grains with
cutoff 2 r_max + skin gives the candidates; each bulk grain's row keeps those within
r_i + r_j + skin (the only ones that can touch before the next rebuild: about 5 in a
dense packing, against 7-12 within the cutoff), sorted by partner id. The contact law
runs once per pair i < j, from a pair list made at each rebuild (`Lists.pair_slot`, the
pairs in the order of their slots in the rows); each slot reads its pair's force and
torque lever back (the reaction with the opposite sign). The tangential history xi
`[2, P]` is kept per pair, in that order; at a rebuild it moves to the new pair list by
partner id. Sorted rows make the force sums independent of when rebuilds happen, so a
run is the same whether the list is rebuilt every step or rarely, alone or batched.

`rebuild` runs `jax_rebuild` (the reference, the GPU and derivative path), or, where the
contact step takes the compiled kernel, the same rebuild as compiled C++
(`jshear.dem.compiled_rebuild`): the same carry to the bit, and far cheaper on a CPU
(benchmarks/RESULTS.md, "The neighbour-list rebuild").
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses, partition

from jshear import status as jstatus
from jshear.dem import compiled_rebuild
from jshear.dem.config import SystemConfig
from jshear.dem.geometry import box, displacement, min_image, positions
from jshear.dem.state import DemCarry
from jshear.run.program import overflowed, until_fits

_PEC = partition.PartitionErrorCode
_NBR_OVERFLOW_BITS = int(_PEC.NEIGHBOR_LIST_OVERFLOW) | int(_PEC.CELL_LIST_OVERFLOW)
GROWTH_FACTOR = 1.5


@dataclasses.dataclass
class Lists:
    """Neighbour data of a batch besides the rows in the state.

    Attributes:
      candidates: jax-md Dense NeighborList over bulk and wall grains (cutoff
        2 r_max + skin), batched `[M, ...]`: the candidates the rows are cut from.
      pair_slot: `[M, P]` int32 each pair's own slot s * n + i, the slot of the pair
        (i, j) in the row of its lower index i < j (bulk-wall pairs: the bulk grain's),
        ascending (padding W * n): the law runs once per pair, on these slots.
      slot_pair: `[M, W, n]` int32 the pair each row slot reads its force, lever and
        history from (its own pair, or the reverse of its partner's; padding P).
      pair_i, pair_j: `[M, P]` int32 each pair's grains i < j (padding 0, 0).
      pair_meff: `[M, P]` each pair's effective mass m_i m_j / (m_i + m_j) (m_i with a
        wall grain; padding 0). Fixed between rebuilds, so made at the rebuild.
    """

    candidates: partition.NeighborList
    pair_slot: jax.Array
    slot_pair: jax.Array
    pair_i: jax.Array
    pair_j: jax.Array
    pair_meff: jax.Array


def pair_capacity(width: int, n: int) -> int:
    """Pairs listed per member for rows of `width` slots over n grains: 0.4 W n (dense
    sheared packings fill ~0.34 W n)."""
    return int(math.ceil(0.4 * width * n))


def grown(width: int) -> int:
    """The growth policy of a row's width on overflow."""
    return int(math.ceil(width * GROWTH_FACTOR))


def padded(a):
    """`[..., P]` pair values and a zero after them, for the padding index P to read."""
    return jnp.concatenate([a, jnp.zeros(a.shape[:-1] + (1,), a.dtype)], axis=-1)


def n_total(cfg: SystemConfig) -> int:
    return cfg.n_grains + 2 * cfg.n_wall


def pair_grains(cfg: SystemConfig, partner, pair_slot):
    """Which entries of a pair list `[P]` of the rows `partner` are pairs, and their
    grains i < j (padding: 0, 0)."""
    n = cfg.n_grains
    valid = pair_slot < partner.shape[0] * n
    slot = jnp.where(valid, pair_slot, 0)
    return valid, jnp.where(valid, slot % n, 0), jnp.where(valid, partner.reshape(-1)[slot], 0)


def pair_meff(cfg: SystemConfig, state, i, j):
    """m_i m_j / (m_i + m_j) of bulk grains i and partners j (m_i for a wall grain,
    infinitely heavy)."""
    dtype = jnp.dtype(cfg.dtype)
    inv_mass_all = jnp.concatenate([1.0 / state.mass, jnp.zeros((2 * cfg.n_wall,), dtype)])
    return 1.0 / (1.0 / state.mass[i] + inv_mass_all[j])


def reach_rows(cfg: SystemConfig, state, pos_all, cand):
    """Grain i's candidates `[n, Wc]` (jax-md, cutoff 2 r_max + skin) cut to the
    pairs within r_i + r_j + skin, sorted by partner id (padding n_total), and how
    many each row holds. Only those pairs can touch before the next rebuild."""
    nt, nw, side = n_total(cfg), cfg.n_wall, box(cfg)
    valid = cand < nt
    j = jnp.where(valid, cand, 0)
    radius_all = (jnp.concatenate([state.radius, jnp.full((2 * nw,), cfg.wall_radius,
                                                          jnp.dtype(cfg.dtype))])
                  if nw else state.radius)
    dx = min_image(state.pos[:, None, 0] - pos_all[j, 0], side[0])
    dz = min_image(state.pos[:, None, 1] - pos_all[j, 1], side[1])
    reach = state.radius[:, None] + radius_all[j] + cfg.skin
    keep = valid & (dx * dx + dz * dz < reach * reach)
    return jnp.sort(jnp.where(keep, cand, nt), axis=-1), jnp.sum(keep, axis=-1)


def pair_lists(cfg: SystemConfig, partner):
    """The pair list of one member's rows `[W, n]`: `Lists.pair_slot` and
    `Lists.slot_pair`, and whether all of it fits (every pair listed and found from both
    sides)."""
    n, nt = cfg.n_grains, n_total(cfg)
    width = partner.shape[0]
    capacity = pair_capacity(width, n)
    flat = partner.reshape(-1)
    grain = jnp.tile(jnp.arange(n), width)
    own = (flat > grain) & (flat < nt)
    pad = capacity  # the padding slots read a zero after the last pair
    (pair_slot,) = jnp.nonzero(own, size=capacity, fill_value=width * n)
    rank = jnp.where(own, jnp.minimum(jnp.cumsum(own) - 1, pad), pad)
    # A slot (i, j < i) reads the pair (j, i), listed at j's slot of partner i.
    back = flat < grain
    j = jnp.where(back, flat, 0)
    match = partner[:, j] == grain[None, :]                       # [W, W n]
    back_slot = jnp.argmax(match, axis=0) * n + j
    found = jnp.any(match, axis=0)
    slot_pair = jnp.where(own, rank, jnp.where(back & found, rank[back_slot], pad))
    fits = (jnp.sum(own) <= capacity) & jnp.all(found | ~back)
    return pair_slot.astype(jnp.int32), slot_pair.reshape(width, n).astype(jnp.int32), fits


def remap_history(cfg: SystemConfig, old_partner, old_xi, partner, pair_slot):
    """One member's history `[2, P_old]` of the pairs of `old_partner`, moved to the
    pairs `pair_slot` of the new rows `partner` by partner id (exact: a pair keeps
    its lower index, so it is found in that grain's old row or nowhere)."""
    _, old_slot_pair, _ = pair_lists(cfg, old_partner)
    valid, i, j = pair_grains(cfg, partner, pair_slot)
    match = old_partner[:, i] == j[None, :]                        # [W_old, P]
    found = valid & jnp.any(match, axis=0)
    old_pair = old_slot_pair[jnp.argmax(match, axis=0), i]
    return jnp.where(found, padded(old_xi)[:, old_pair], 0.0)


def row_sign(cfg: SystemConfig, partner):
    """`[W, n]` +1 where a row slot's partner has the higher index (the slot holds its
    pair from its own side), -1 where it reads the reaction."""
    return jnp.where(partner > jnp.arange(cfg.n_grains), 1.0, -1.0).astype(jnp.dtype(cfg.dtype))


def slot_history(cfg: SystemConfig, state):
    """One member's history per row slot `[2, W, n]` (from the row grain's side:
    the reaction's sign for the higher index), from the per-pair history."""
    _, slot_pair, _ = pair_lists(cfg, state.partner)
    return row_sign(cfg, state.partner) * padded(state.xi)[:, slot_pair]


def pair_history(cfg: SystemConfig, partner, xi_slots):
    """`[2, P]` the per-pair history of a per-slot one `[2, W, n]` (the layout of
    packings written before the history was kept per pair)."""
    n = cfg.n_grains
    pair_slot, _, _ = pair_lists(cfg, partner)
    valid = pair_slot < partner.shape[0] * n
    flat = xi_slots.reshape(xi_slots.shape[0], partner.shape[0] * n)
    return jnp.where(valid, flat[:, jnp.where(valid, pair_slot, 0)], 0.0)  # own slots


def cutoff(cfg: SystemConfig) -> float:
    """jax-md's cutoff of the candidates: 2 r_max + skin (r_max: the larger of the bulk
    and wall grains' radii)."""
    return float(2 * max(cfg.max_radius, cfg.wall_radius if cfg.n_wall else 0.0) + cfg.skin)


_GRIDS: dict = {}


def _grid_key(cfg: SystemConfig):
    return (float(cfg.lx), float(cfg.box_z), str(cfg.dtype), cutoff(cfg))


@functools.lru_cache(maxsize=None)
def neighbor_fn(cfg: SystemConfig):
    """jax-md's Dense cell-list neighbour function over bulk and wall grains (and, for the
    compiled rebuild, jax-md's numbers of it, `compiled_rebuild.grid_of`, made with it)."""
    fns = partition.neighbor_list(displacement(cfg), box(cfg), cutoff(cfg), dr_threshold=0.0,
                                  capacity_multiplier=1.0,
                                  format=partition.NeighborListFormat.Dense)
    _GRIDS.setdefault(_grid_key(cfg), compiled_rebuild.grid_of(box(cfg), cutoff(cfg)))
    return fns


def grid(cfg: SystemConfig) -> compiled_rebuild.Grid:
    """The `compiled_rebuild.Grid` of `neighbor_fn(cfg)`'s lists (made now where no list
    of this geometry was made before)."""
    key = _grid_key(cfg)
    if key not in _GRIDS:
        _GRIDS[key] = compiled_rebuild.grid_of(box(cfg), cutoff(cfg))
    return _GRIDS[key]


def rebuild(cfg: SystemConfig, carry: DemCarry, width: int | None = None) -> DemCarry:
    """New rows of `width` slots (static; None: the states' width) and their pair
    lists for a batch, each pair's history moved to the same pair in the new list.

    The compiled rebuild (`compiled_rebuild`) where the contact step takes the compiled
    kernel, `cfg.compiled_rebuild` and the handler serves the list (decided at trace time), the JAX rebuild
    (`jax_rebuild`, the reference) elsewhere: the same carry, integers and bits alike.
    """
    states = carry.state
    history_fits = states.xi.shape[-1] == pair_capacity(states.partner.shape[-2], cfg.n_grains)
    if history_fits and compiled_rebuild.uses_compiled(cfg, carry.contacts.candidates,
                                                       grid(cfg)):
        return _compiled_rebuild(cfg, width, carry)
    return jax_rebuild(cfg, carry, width)


def jax_rebuild(cfg: SystemConfig, carry: DemCarry, width: int | None = None) -> DemCarry:
    """`rebuild` in JAX: jax-md's candidate list (`neighbor_fn`), `reach_rows`,
    `pair_lists`, `remap_history` and the pairs' constants, vmapped over the batch."""
    n, nt = cfg.n_grains, n_total(cfg)
    states, lists = carry.state, carry.contacts
    pos_all = jax.vmap(lambda s: positions(cfg, s))(states)
    nbrs = jax.vmap(lambda p, nb: nb.update(p))(pos_all, lists.candidates)
    rows, count = jax.vmap(lambda s, p, c: reach_rows(cfg, s, p, c))(states, pos_all,
                                                                     nbrs.idx[:, :n])
    width = states.partner.shape[-2] if width is None else width
    if rows.shape[-1] < width:
        rows = jnp.pad(rows, ((0, 0), (0, 0), (0, width - rows.shape[-1])),
                       constant_values=nt)
    partner = jnp.swapaxes(rows[..., :width], -1, -2).astype(jnp.int32)
    pair_slot, slot_pair, pairs_fit = jax.vmap(lambda p: pair_lists(cfg, p))(partner)
    xi = jax.vmap(lambda op, ox, p, ps: remap_history(cfg, op, ox, p, ps))(
        states.partner, states.xi, partner, pair_slot)

    def pair_constants(state, partner, pair_slot):
        valid, i, j = pair_grains(cfg, partner, pair_slot)
        return i, j, jnp.where(valid, pair_meff(cfg, state, i, j), 0.0)
    pair_i, pair_j, meff = jax.vmap(pair_constants)(states, partner, pair_slot)
    overflow = (((nbrs.error.code.astype(jnp.int32) & _NBR_OVERFLOW_BITS) != 0)
                | jnp.any(count > width, axis=-1) | ~pairs_fit)
    code = states.status | jnp.where(overflow, jstatus.NEIGHBOR_OVERFLOW, 0).astype(jnp.int32)
    return DemCarry(dataclasses.replace(states, partner=partner, xi=xi, status=code),
                    Lists(nbrs, pair_slot, slot_pair, pair_i, pair_j, meff))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _compiled_rebuild(cfg: SystemConfig, width: int | None, carry: DemCarry) -> DemCarry:
    """`jax_rebuild` by the compiled handler, the members of the batch looped over in
    C++; the carry's structure, jax-md's candidate list included, is the JAX rebuild's.
    (The history `[n_xi, P]` must be that of rows of the states' width: P =
    `pair_capacity(W, n)`, as every state's is.)"""
    n = cfg.n_grains
    states, lists = carry.state, carry.contacts
    cand = lists.candidates
    width = states.partner.shape[-2] if width is None else width
    pos_all = jax.vmap(lambda s: positions(cfg, s))(states)
    call = functools.partial(
        compiled_rebuild.rebuild_lists, box=box(cfg), grid=grid(cfg),
        cell_capacity=cand.cell_list_capacity, max_occupancy=cand.max_occupancy,
        wall_radius=cfg.wall_radius, skin=cfg.skin, width=width,
        n_pairs=pair_capacity(width, n))
    idx, error, partner, pair_slot, slot_pair, pair_i, pair_j, meff, xi, flags = jax.vmap(
        call)(pos_all, states.radius, states.mass, states.partner, states.xi, cand.error.code)
    nbrs = dataclasses.replace(cand, idx=idx, reference_position=pos_all,
                               error=partition.PartitionError(error))
    overflow = ((error.astype(jnp.int32) & _NBR_OVERFLOW_BITS) != 0) | (flags != 0)
    code = states.status | jnp.where(overflow, jstatus.NEIGHBOR_OVERFLOW, 0).astype(jnp.int32)
    return DemCarry(dataclasses.replace(states, partner=partner, xi=xi, status=code),
                    Lists(nbrs, pair_slot, slot_pair, pair_i, pair_j, meff))


@_compiled_rebuild.defjvp
def _compiled_rebuild_jvp(cfg, width, primals, tangents):
    # The handler has no derivative rules: differentiate the JAX rebuild (the values
    # under differentiation are then its own, the same).
    return jax.jvp(lambda c: jax_rebuild(cfg, c, width), primals, tangents)


def allocate(cfg: SystemConfig, states, width: int) -> Lists:
    """Host side: empty batched `Lists` for `states` whose jax-md candidate list (pairs
    within the cutoff) is wide enough for rows of `width` contact candidates (pairs
    within r_i + r_j + skin, a narrower set): twice that. `rebuild(cfg, carry, width)`
    then makes the rows and the pair lists."""
    n, dtype = cfg.n_grains, jnp.dtype(cfg.dtype)
    template = _candidates(cfg, states, width)
    m = states.pos.shape[0]
    batched = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (m,) + x.shape), template)
    pairs = jnp.zeros((m, pair_capacity(width, n)), jnp.int32)
    return Lists(batched, pairs, jnp.zeros((m, width, n), jnp.int32), pairs, pairs,
                 jnp.zeros(pairs.shape, dtype))


_TEMPLATES: dict = {}


def _candidates(cfg: SystemConfig, states, width: int) -> partition.NeighborList:
    """A jax-md candidate list for rows of `width`, one per (config, width) for the life of
    the process: the first packing sizes it, later ones reuse it (`rebuild` fills it from
    their positions and flags an overflow, on which the rows grow). One list, one pytree
    structure (jax-md makes its update functions anew at every allocation, and sizes the
    cell list by the packing at hand): compiled programs are reused across sweeps, seeds
    and resumes. The rows are sorted, so the results don't depend on the capacities."""
    key = (cfg, width)
    if key not in _TEMPLATES:
        pos0 = jnp.asarray(np.asarray(jax.vmap(lambda s: positions(cfg, s))(states))[0])
        nb_fn = neighbor_fn(cfg)
        occupancy = nb_fn.allocate(pos0).idx.shape[1]
        # The cell list gets the same extra capacity, for the denser packings to come,
        # rounded up to a multiple of 8 (more room is safe).
        nbrs = nb_fn.allocate(pos0, extra_capacity=max(0, 2 * width - occupancy))
        capacity = nbrs.cell_list_capacity
        if capacity is not None:
            capacity = -(-capacity // 8) * 8
        _TEMPLATES[key] = dataclasses.replace(nbrs, cell_list_capacity=capacity)
    return _TEMPLATES[key]


@functools.lru_cache(maxsize=None)
def _jit_rebuild(cfg: SystemConfig):
    return jax.jit(functools.partial(rebuild, cfg), static_argnums=1)


def attach_list(cfg: SystemConfig, states, width: int, timing: dict | None = None) -> DemCarry:
    """A fresh batched neighbour list and rows of at least `width` slots for `states`
    (host side), each pair's history carried to the same pair in the new list. Rows too
    narrow for the packing grow (`grown`) until they hold it (`until_fits`, counted in
    timing["neighbor_regrowths"])."""
    # A fresh list: an overflow flag of the one it replaces no longer holds.
    states = dataclasses.replace(
        states, status=states.status & jnp.int32(~jstatus.NEIGHBOR_OVERFLOW))
    rebuild_c = _jit_rebuild(cfg)

    def attempt(width):
        carry = rebuild_c(DemCarry(states, allocate(cfg, states, width)), width)
        return carry, overflowed(carry.state.status)
    carry, _ = until_fits(attempt, grown, width, timing=timing)
    return carry


def regrow(cfg: SystemConfig, carry: DemCarry) -> DemCarry:
    """More neighbour capacity (host side): a wider list, history carried by partner id.
    (The driver reruns the chunk from the state before it, whose status is clean.)"""
    return attach_list(cfg, carry.state, grown(carry.state.partner.shape[-2]))
