// The DEM neighbour-list rebuild of jshear (jshear.dem.pairs.jax_rebuild) as an XLA FFI
// handler for the CPU, one member after another (a vmapped batch arrives whole,
// "broadcast_all"). Integer results equal the JAX rebuild's, float results (effective
// masses, the moved history) are the same bits:
//   1. jax-md's cell list over the bulk and wall grains (jax_md.partition.cell_list, the
//      grid of `neighbor_fn`), from each particle's cell (its hash ix + iz cells_x, made
//      by XLA as jax-md makes it: XLA divides by a constant as a product with its
//      reciprocal): the particles in hash order (a stable sort: ascending id within a
//      cell) and, within a cell, in the order of their slots ((sorted position) mod the
//      cell capacity), a cell holding more than its capacity flagged (CELL_LIST_OVERFLOW);
//   2. jax-md's Dense candidate list (`candidates.idx` [n_total, C]): for every particle
//      the others of the 3 x 3 neighbouring cells (x shift outer, z shift inner) within
//      the cutoff by jax-md's periodic metric (mod(dR + side / 2, side) - side / 2), in
//      that order, the first C kept (padding n_total), more than C flagged
//      (NEIGHBOR_LIST_OVERFLOW). The metric's exact value is needed only near the cutoff:
//      elsewhere a cheaper image decides (step 2's band, below);
//   3. each bulk grain's row: its candidates within r_i + r_j + skin at the minimum image
//      d - side round(d / side) (jshear.dem.pairs.reach_rows), sorted by id, the first W
//      kept (padding n_total), more than W flagged;
//   4. the pair list as jshear.dem.pairs.pair_lists makes it (pair_slot, slot_pair), each
//      pair's grains and effective mass (pair_grains, pair_meff), pairs beyond the list's
//      capacity or a reaction slot whose pair is missing flagged;
//   5. the history moved to the new pairs by partner id (remap_history): pair (i, j),
//      i < j, reads the history of the old pair at the first slot of i's old row that
//      holds j, zero where there is none.
// Steps 2 and 3 are one pass over the particles' 3 x 3 cells, laid out column by column
// so that a column's 3 cells are one run of slots.
//
// The tests compare as the JAX rebuild's do, with IEEE operations in its order and no FMA
// (-ffp-contract=off). XLA's CPU code may contract the reach test's dx dx + dz dz into an
// FMA: a pair within an ulp of r_i + r_j + skin could then be listed by one rebuild and
// not the other. Such a pair can't touch before the next rebuild (the skin's guarantee),
// so the forces, and the trajectory, are the same either way; only the list's layout
// would differ. (jax-md's metric is a reduction: XLA computed it without FMA wherever
// measured, on the machines at hand.)
//
// Buffers (a leading batch of M members on every one; a batch of 1 on an input is read
// by every member):
//   pos          [M, n_total, 2]   bulk grains then the walls' (x, z)
//   cell         [M, n_total] int32 each particle's cell (jax-md's hash)
//   radius, mass [M, n]
//   old_partner  [M, W_old, n] int32, old_xi [M, n_xi, P_old] (n_xi 2 or 0)
//   old_error    [M] uint8          jax-md's error code of the list being replaced
// Results:
//   idx [M, n_total, C] int32, error [M] uint8 (old | new bits), partner [M, W, n],
//   pair_slot [M, P], slot_pair [M, W, n], pair_i, pair_j [M, P] int32, pair_meff [M, P],
//   xi [M, n_xi, P], flags [M] int32 (1: a row holds more than W, 2: the pair list does not
//   fit).
// Every buffer's type and shape is checked first (csrc/ffi_batch.h): a mismatch is an
// invalid-argument error naming the buffer and both shapes.
//
// Linked into the contact kernel's shared object (setup.py), which says what it was
// built against (csrc/dem_contact.cc).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include "ffi_batch.h"
#include "periodic.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr uint8_t kNeighborListOverflow = 1;  // jax_md.partition.PartitionErrorCode
constexpr uint8_t kCellListOverflow = 2;
constexpr int32_t kRowOverflow = 1;
constexpr int32_t kPairsOverflow = 2;

template <typename T>
struct Geometry {
  T lx, lz, half_lx, half_lz;       // the periodic box (jax-md's and the minimum image's)
  T wall_radius, skin, cutoff_sq;
  T band;                           // relative width of the cutoff's exact-metric band
  int32_t cells_x, cells_z, capacity;
};

// jax-md's periodic square distance (space.periodic, square_distance), in its order.
template <typename T>
inline T jaxmd_d2(const Geometry<T>& g, T dx, T dz) {
  const T wx = floored_mod(dx + g.half_lx, g.lx) - g.half_lx;
  const T wz = floored_mod(dz + g.half_lz, g.lz) - g.half_lz;
  return wx * wx + wz * wz;
}

// A cheap image, within a few ulps of the box of jax-md's metric (see `band`);
// branch-free (side * 0 = 0 and d - 0 = d: no wrap, no rounding).
template <typename T>
inline T quick_image(T d, T side, T half) {
  return d - side * (T(d > half) - T(d < -half));
}

inline int32_t wrap_cell(int32_t c, int32_t cells) {  // jnp.mod for c in [-1, cells]
  return c < 0 ? c + cells : (c >= cells ? c - cells : c);
}

// The candidate test where the plain difference can't decide (a pair across the
// periodic box, or within `band` of the cutoff): the cheap image decides away from the
// cutoff, jax-md's metric at it; the reach at jshear's minimum image (the cheap image's
// bits within half a box; beyond that out of reach at either image, or, beyond one box,
// the minimum image itself).
template <typename T>
void test(const Geometry<T>& g, T dx, T dz, T reach, T lo, T hi, bool& within, bool& keep) {
  const T qx = quick_image(dx, g.lx, g.half_lx), qz = quick_image(dz, g.lz, g.half_lz);
  const T q2 = qx * qx + qz * qz;
  const bool inside = (std::fabs(qx) <= g.half_lx) & (std::fabs(qz) <= g.half_lz);
  within = (inside & ((q2 < lo) | (q2 > hi))) ? q2 < lo : jaxmd_d2(g, dx, dz) < g.cutoff_sq;
  T d2 = q2;
  if (!inside) {
    const T mx = min_image(dx, g.lx), mz = min_image(dz, g.lz);
    d2 = mx * mx + mz * mz;
  }
  keep = d2 < reach * reach;
}

template <typename T>
struct Scratch {
  std::vector<int32_t> cell_of, count, first, start, fill, slotted, found, row, major, rank;
  std::vector<int32_t> old_major, old_rank;
  std::vector<T> sx, sz, sr;  // positions and radii in cell order (jax-md's buffer)
};

template <typename T>
struct Member {
  const T *pos, *radius, *mass, *old_xi;
  const int32_t *cell, *old_partner;
  uint8_t old_error;
  int32_t *idx, *partner, *pair_slot, *slot_pair, *pair_i, *pair_j;
  T *meff, *xi;
  uint8_t* error;
  int32_t* flags;
};

template <typename T>
bool member_rebuild(const Geometry<T>& g, int64_t n, int64_t nt, int64_t C, int64_t W,
                    int64_t P, int64_t W_old, int64_t P_old, int64_t n_xi, const Member<T>& m,
                    Scratch<T>& sc) {
  const int32_t nt32 = int32_t(nt), n32 = int32_t(n);
  const int64_t n_cells = int64_t(g.cells_x) * g.cells_z;
  const int32_t cap = g.capacity;
  sc.cell_of.resize(nt);
  sc.count.assign(n_cells, 0);
  sc.start.resize(n_cells + 1);
  sc.first.resize(n_cells);
  sc.slotted.resize(nt);
  sc.sx.resize(nt);
  sc.sz.resize(nt);
  sc.sr.resize(nt);
  // 1. The cell list.
  for (int64_t p = 0; p < nt; ++p) {
    const int32_t h = m.cell[p];
    if (h < 0 || h >= n_cells) return false;
    sc.cell_of[p] = h;
    ++sc.count[h];
  }
  bool cell_overflow = false;
  int32_t before = 0;  // jax-md's sorted position of a cell's first particle
  for (int64_t h = 0; h < n_cells; ++h) {
    cell_overflow |= sc.count[h] > cap;
    sc.first[h] = before;
    before += sc.count[h];
  }
  // The particles are laid out cell by cell in column order (cell (ix, iz) at
  // iz + ix cells_z: the 3 cells of a column of the 3 x 3 neighbourhood lie side by
  // side, in jax-md's order of the z shifts), and within a cell in jax-md's order:
  // its slot of the k-th particle (ascending id) is (first + k) mod capacity, so the
  // slots run from k0 = (-first) mod capacity, wrapping. (A cell over capacity is
  // flagged, and its scatter collides: any order does.)
  sc.start[0] = 0;
  for (int64_t c = 0; c < n_cells; ++c) {  // c = iz + ix cells_z
    const int64_t h = (c % g.cells_z) * g.cells_x + c / g.cells_z;
    sc.start[c + 1] = sc.start[c] + sc.count[h];
  }
  sc.fill.assign(n_cells, 0);
  for (int64_t p = 0; p < nt; ++p) {
    const int32_t h = sc.cell_of[p];
    const int32_t col = (h % g.cells_x) * g.cells_z + h / g.cells_x;
    const int32_t c = sc.count[h], f = sc.first[h];
    const int32_t k = sc.fill[h]++;
    int32_t k0 = c <= cap ? int32_t((cap - f % cap) % cap) : 0;
    if (k0 >= c) k0 = 0;
    const int32_t at = sc.start[col] + (k >= k0 ? k - k0 : k + (c - k0));
    sc.slotted[at] = int32_t(p);
    sc.sx[at] = m.pos[2 * p];
    sc.sz[at] = m.pos[2 * p + 1];
    sc.sr[at] = p < n ? m.radius[p] : g.wall_radius;
  }
  // 2. The candidates within the cutoff, in jax-md's order, gathered branch-free into
  // `found` (every slot of the 9 cells written, the count advanced where it is one);
  // 3. for a bulk grain, its row from the first C of them: those within r_i + r_j + skin
  // at jshear's minimum image (d - side round(d / side): the cheap image's bits wherever
  // |d| < side / 2, and a pair farther than that is out of reach at either image),
  // sorted by id.
  const T cut2 = g.cutoff_sq;
  const T lo = cut2 * (T(1) - g.band), hi = cut2 * (T(1) + g.band);
  sc.found.resize(size_t(9) * cap + 1);
  sc.row.resize(size_t(9) * cap + 1);

  sc.major.resize(n * W);
  int32_t* __restrict found = sc.found.data();
  int32_t* __restrict row = sc.row.data();
  int32_t* __restrict major = sc.major.data();  // the rows grain-major, [n, W]
  const T* __restrict sx = sc.sx.data();
  const T* __restrict sz = sc.sz.data();
  const T* __restrict sr = sc.sr.data();
  const int32_t* __restrict slotted = sc.slotted.data();
  int32_t occupancy = 0, flags = 0;
  for (int64_t i = 0; i < nt; ++i) {
    const T xi_ = m.pos[2 * i], zi = m.pos[2 * i + 1];
    const bool bulk = i < n;
    const T ri = bulk ? m.radius[i] : T(0);
    const int32_t h = sc.cell_of[i];
    const int32_t ix = h % g.cells_x, iz = h / g.cells_x;
    // Each column's 3 cells in one run where they lie side by side (no wrap in z, no
    // cell over capacity); cell by cell otherwise.
    const bool runs = !cell_overflow & (iz >= 1) & (iz + 1 < g.cells_z);
    const int32_t zs[3] = {wrap_cell(iz - 1, g.cells_z), iz, wrap_cell(iz + 1, g.cells_z)};
    int32_t k = 0, r = 0;
    for (int32_t a = -1; a <= 1; ++a) {  // jax-md's order: x shift outer, z shift inner
      const int32_t col = wrap_cell(ix + a, g.cells_x) * g.cells_z;
      for (int32_t b = 0; b < (runs ? 1 : 3); ++b) {
        int32_t s0, s1;
        if (runs) {
          s0 = sc.start[col + iz - 1];
          s1 = sc.start[col + iz + 2];
        } else {
          s0 = sc.start[col + zs[b]];
          s1 = std::min(sc.start[col + zs[b] + 1], s0 + cap);
        }
        for (int32_t s = s0; s < s1; ++s) {
          const int32_t j = slotted[s];
          const T dx = xi_ - sx[s], dz = zi - sz[s];
          const T d2 = dx * dx + dz * dz;
          const T reach = (ri + sr[s]) + g.skin;
          bool within = d2 < lo, keep = d2 < reach * reach;
          // Within half a box (no image to take: d is the cheap image and jshear's
          // minimum image alike) and away from the cutoff, d decides; elsewhere `test`.
          const bool plain = (std::fabs(dx) <= g.half_lx) & (std::fabs(dz) <= g.half_lz);
          if (__builtin_expect(!(plain & (within | (d2 > hi))), 0))
            test(g, dx, dz, reach, lo, hi, within, keep);
          within &= j != int32_t(i);
          found[k] = j;
          row[r] = j;
          r += within & keep & (k < C);
          k += within;
        }
      }
    }
    int32_t* out = m.idx + i * C;
    const int32_t kept = int32_t(std::min<int64_t>(k, C));
    for (int32_t c = 0; c < kept; ++c) out[c] = found[c];
    for (int32_t c = kept; c < C; ++c) out[c] = nt32;
    occupancy = std::max(occupancy, k);
    if (bulk) {
      std::sort(row, row + r);
      if (r > W) flags |= kRowOverflow;
      int32_t* mine = major + i * W;
      for (int64_t t = 0; t < W; ++t) mine[t] = t < r ? row[t] : nt32;
    }
  }
  *m.error = m.old_error | (cell_overflow ? kCellListOverflow : 0) |
             (occupancy > C ? kNeighborListOverflow : 0);
  for (int64_t t = 0; t < W; ++t)
    for (int64_t i = 0; i < n; ++i) m.partner[t * n + i] = major[i * W + t];
  // 4. The pair list: the own slots (partner above the row's grain) ranked in slot order.
  const int64_t wn = W * n;
  const int32_t pad = int32_t(P);
  sc.rank.resize(wn);
  int64_t own = 0;
  for (int64_t t = 0; t < W; ++t)
    for (int64_t i = 0; i < n; ++i) {
      const int64_t q = t * n + i;
      const int32_t j = m.partner[q];
      const bool mine = (j > int32_t(i)) & (j < nt32);
      sc.rank[q] = mine ? int32_t(std::min<int64_t>(own, P)) : pad;
      if (mine & (own < P)) {  // its grains and effective mass (pair_grains, pair_meff)
        m.pair_slot[own] = int32_t(q);
        m.pair_i[own] = int32_t(i);
        m.pair_j[own] = j;
        const T inv_j = j < n32 ? T(1) / m.mass[j] : T(0);
        m.meff[own] = T(1) / (T(1) / m.mass[i] + inv_j);
      }
      own += mine;
    }
  for (int64_t p = std::min(own, P); p < P; ++p) {
    m.pair_slot[p] = int32_t(wn);
    m.pair_i[p] = 0;
    m.pair_j[p] = 0;
    m.meff[p] = T(0);
  }
  if (own > P) flags |= kPairsOverflow;
  for (int64_t t = 0; t < W; ++t)
    for (int64_t i = 0; i < n; ++i) {
      const int64_t q = t * n + i;
      const int32_t j = m.partner[q];
      if (j > int32_t(i) && j < nt32) {
        m.slot_pair[q] = sc.rank[q];
      } else if (j < int32_t(i)) {  // the reaction: the pair (j, i) at j's first slot of i
        const int32_t* theirs = major + int64_t(j) * W;
        int64_t u = 0;
        while (u < W && theirs[u] != int32_t(i)) ++u;
        if (u == W) flags |= kPairsOverflow;
        m.slot_pair[q] = u < W ? sc.rank[u * n + j] : pad;
      } else {
        m.slot_pair[q] = pad;
      }
    }
  // 5. The history, moved by partner id (the old rows and their pairs' ranks grain-major).
  if (n_xi) {
    sc.old_major.resize(n * W_old);
    sc.old_rank.resize(n * W_old);
    int64_t own_old = 0;
    for (int64_t t = 0; t < W_old; ++t)
      for (int64_t i = 0; i < n; ++i) {
        const int32_t j = m.old_partner[t * n + i];
        const bool mine = (j > int32_t(i)) & (j < nt32);
        sc.old_major[i * W_old + t] = j;
        sc.old_rank[i * W_old + t] = mine ? int32_t(std::min<int64_t>(own_old, P_old))
                                          : int32_t(P_old);
        own_old += mine;
      }
    for (int64_t p = 0; p < P; ++p) {
      T x0 = T(0), x1 = T(0);
      if (m.pair_slot[p] < wn) {
        const int64_t i = m.pair_i[p];
        const int32_t j = m.pair_j[p];
        const int32_t* theirs = sc.old_major.data() + i * W_old;
        int64_t u = 0;
        while (u < W_old && theirs[u] != j) ++u;
        if (u < W_old) {
          const int32_t op = sc.old_rank[i * W_old + u];
          if (op < P_old) {
            x0 = m.old_xi[op];
            x1 = m.old_xi[P_old + op];
          }
        }
      }
      m.xi[p] = x0;
      m.xi[P + p] = x1;
    }
  }
  *m.flags = flags;
  return true;
}


template <typename T>
ffi::Error run(const Geometry<T>& g, ffi::AnyBuffer pos, ffi::AnyBuffer cell,
               ffi::AnyBuffer radius, ffi::AnyBuffer mass, ffi::AnyBuffer old_partner,
               ffi::AnyBuffer old_xi, ffi::AnyBuffer old_error, ffi::AnyBuffer idx,
               ffi::AnyBuffer error, ffi::AnyBuffer partner, ffi::AnyBuffer pair_slot,
               ffi::AnyBuffer slot_pair, ffi::AnyBuffer pair_i, ffi::AnyBuffer pair_j,
               ffi::AnyBuffer meff, ffi::AnyBuffer xi, ffi::AnyBuffer flags) {
  constexpr const char* who = "dem_rebuild";
  const auto F = pos.element_type(), I = ffi::DataType::S32, U8 = ffi::DataType::U8;
  if (g.cells_x < 1 || g.cells_z < 1 || g.capacity < 1)
    return ffi::Error::InvalidArgument("dem_rebuild: bad cell grid");
  // The batch from flags [M] (a result), the sizes from the buffers that define them:
  // n_total pos's, n radius's, C idx's, W partner's, P pair_slot's, W_old old_partner's,
  // (n_xi, P_old) old_xi's; every buffer is then checked against them.
  const Batch batch = batch_of(flags, 0);
  const int64_t M = batch.members;
  const int64_t nt = dim_from_end(pos, 1), n = dim_from_end(radius, 0);
  const int64_t C = dim_from_end(idx, 0), W = dim_from_end(partner, 1);
  const int64_t P = dim_from_end(pair_slot, 0), W_old = dim_from_end(old_partner, 1);
  const int64_t P_old = dim_from_end(old_xi, 0), n_xi = dim_from_end(old_xi, 1);
  JSHEAR_CHECK(check_buffer(who, "flags", flags, I, batch, {}));
  struct In {
    const char* name;
    const ffi::AnyBuffer* b;
    ffi::DataType type;
    Dims member;
    int64_t stride;
  };
  In ins[] = {{"pos", &pos, F, {nt, 2}, 0},
              {"cell", &cell, I, {nt}, 0},
              {"radius", &radius, F, {n}, 0},
              {"mass", &mass, F, {n}, 0},
              {"old_partner", &old_partner, I, {W_old, n}, 0},
              {"old_xi", &old_xi, F, {n_xi, P_old}, 0},
              {"old_error", &old_error, U8, {}, 0}};
  for (auto& in : ins)
    JSHEAR_CHECK(check_buffer(who, in.name, *in.b, in.type, batch, in.member, true, &in.stride));
  JSHEAR_CHECK(check_buffer(who, "idx", idx, I, batch, {nt, C}));
  JSHEAR_CHECK(check_buffer(who, "error", error, U8, batch, {}));
  JSHEAR_CHECK(check_buffer(who, "partner", partner, I, batch, {W, n}));
  JSHEAR_CHECK(check_buffer(who, "pair_slot", pair_slot, I, batch, {P}));
  JSHEAR_CHECK(check_buffer(who, "slot_pair", slot_pair, I, batch, {W, n}));
  JSHEAR_CHECK(check_buffer(who, "pair_i", pair_i, I, batch, {P}));
  JSHEAR_CHECK(check_buffer(who, "pair_j", pair_j, I, batch, {P}));
  JSHEAR_CHECK(check_buffer(who, "pair_meff", meff, F, batch, {P}));
  JSHEAR_CHECK(check_buffer(who, "xi", xi, F, batch, {n_xi, P}));
  if (n > nt || (n_xi != 0 && n_xi != 2))
    return ffi::Error::InvalidArgument(
        "dem_rebuild: radius has " + std::to_string(n) + " grains of pos's " +
        std::to_string(nt) + ", old_xi " + std::to_string(n_xi) + " rows (0 or 2)");
  thread_local Scratch<T> scratch;
  for (int64_t k = 0; k < M; ++k) {
    Member<T> m;
    m.pos = pos.reinterpret_data<T>() + k * ins[0].stride;
    m.cell = cell.reinterpret_data<int32_t>() + k * ins[1].stride;
    m.radius = radius.reinterpret_data<T>() + k * ins[2].stride;
    m.mass = mass.reinterpret_data<T>() + k * ins[3].stride;
    m.old_partner = old_partner.reinterpret_data<int32_t>() + k * ins[4].stride;
    m.old_xi = old_xi.reinterpret_data<T>() + k * ins[5].stride;
    m.old_error = old_error.reinterpret_data<uint8_t>()[k * ins[6].stride];
    m.idx = idx.reinterpret_data<int32_t>() + k * nt * C;
    m.error = error.reinterpret_data<uint8_t>() + k;
    m.partner = partner.reinterpret_data<int32_t>() + k * W * n;
    m.pair_slot = pair_slot.reinterpret_data<int32_t>() + k * P;
    m.slot_pair = slot_pair.reinterpret_data<int32_t>() + k * W * n;
    m.pair_i = pair_i.reinterpret_data<int32_t>() + k * P;
    m.pair_j = pair_j.reinterpret_data<int32_t>() + k * P;
    m.meff = meff.reinterpret_data<T>() + k * P;
    m.xi = xi.reinterpret_data<T>() + k * n_xi * P;
    m.flags = flags.reinterpret_data<int32_t>() + k;
    if (!member_rebuild<T>(g, n, nt, C, W, P, W_old, P_old, n_xi, m, scratch))
      return ffi::Error::InvalidArgument("dem_rebuild: a cell outside the grid");
  }
  return ffi::Error::Success();
}

template <typename T>
Geometry<T> geometry(double lx, double lz, double wall_radius, double skin, double cutoff_sq,
                     int64_t cells_x, int64_t cells_z, int64_t capacity) {
  Geometry<T> g;
  g.lx = T(lx);
  g.lz = T(lz);
  g.half_lx = g.lx * T(0.5);
  g.half_lz = g.lz * T(0.5);
  g.wall_radius = T(wall_radius);
  g.skin = T(skin);
  g.cutoff_sq = T(cutoff_sq);
  // The cheap image and jax-md's differ by at most ~2 ulps of the box per component (one
  // rounding each in the cheap one, three in jax-md's): a relative band of
  // 64 eps (1 + box / cutoff) around the cutoff holds every pair where they could
  // disagree on the test; inside it jax-md's metric decides.
  const T eps = std::numeric_limits<T>::epsilon();
  const T cut = std::sqrt(g.cutoff_sq);
  g.band = T(64) * eps * (T(1) + std::max(g.lx, g.lz) / cut);
  g.cells_x = int32_t(cells_x);
  g.cells_z = int32_t(cells_z);
  g.capacity = int32_t(capacity);
  return g;
}

ffi::Error dem_rebuild_impl(double lx, double lz, double wall_radius, double skin,
                            double cutoff_sq, int64_t cells_x, int64_t cells_z,
                            int64_t capacity, ffi::AnyBuffer pos, ffi::AnyBuffer cell,
                            ffi::AnyBuffer radius, ffi::AnyBuffer mass,
                            ffi::AnyBuffer old_partner, ffi::AnyBuffer old_xi,
                            ffi::AnyBuffer old_error, ffi::Result<ffi::AnyBuffer> idx,
                            ffi::Result<ffi::AnyBuffer> error,
                            ffi::Result<ffi::AnyBuffer> partner,
                            ffi::Result<ffi::AnyBuffer> pair_slot,
                            ffi::Result<ffi::AnyBuffer> slot_pair,
                            ffi::Result<ffi::AnyBuffer> pair_i,
                            ffi::Result<ffi::AnyBuffer> pair_j,
                            ffi::Result<ffi::AnyBuffer> meff, ffi::Result<ffi::AnyBuffer> xi,
                            ffi::Result<ffi::AnyBuffer> flags) {
  const auto dtype = pos.element_type();
  if (dtype == ffi::DataType::F64)
    return run<double>(geometry<double>(lx, lz, wall_radius, skin, cutoff_sq, cells_x, cells_z,
                                        capacity),
                       pos, cell, radius, mass, old_partner, old_xi, old_error, *idx, *error,
                       *partner, *pair_slot, *slot_pair, *pair_i, *pair_j, *meff, *xi, *flags);
  if (dtype == ffi::DataType::F32)
    return run<float>(geometry<float>(lx, lz, wall_radius, skin, cutoff_sq, cells_x, cells_z,
                                      capacity),
                      pos, cell, radius, mass, old_partner, old_xi, old_error, *idx, *error,
                      *partner, *pair_slot, *slot_pair, *pair_i, *pair_j, *meff, *xi, *flags);
  return ffi::Error::InvalidArgument(std::string("dem_rebuild: pos is ") + type_name(dtype) +
                                     ", expected float32 or float64");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JshearDemRebuild, dem_rebuild_impl,
    ffi::Ffi::Bind()
        .Attr<double>("lx")
        .Attr<double>("lz")
        .Attr<double>("wall_radius")
        .Attr<double>("skin")
        .Attr<double>("cutoff_sq")
        .Attr<int64_t>("cells_x")
        .Attr<int64_t>("cells_z")
        .Attr<int64_t>("capacity")
        .Arg<ffi::AnyBuffer>()   // pos
        .Arg<ffi::AnyBuffer>()   // cell
        .Arg<ffi::AnyBuffer>()   // radius
        .Arg<ffi::AnyBuffer>()   // mass
        .Arg<ffi::AnyBuffer>()   // old_partner
        .Arg<ffi::AnyBuffer>()   // old_xi
        .Arg<ffi::AnyBuffer>()   // old_error
        .Ret<ffi::AnyBuffer>()   // idx
        .Ret<ffi::AnyBuffer>()   // error
        .Ret<ffi::AnyBuffer>()   // partner
        .Ret<ffi::AnyBuffer>()   // pair_slot
        .Ret<ffi::AnyBuffer>()   // slot_pair
        .Ret<ffi::AnyBuffer>()   // pair_i
        .Ret<ffi::AnyBuffer>()   // pair_j
        .Ret<ffi::AnyBuffer>()   // pair_meff
        .Ret<ffi::AnyBuffer>()   // xi
        .Ret<ffi::AnyBuffer>());  // flags
