// The near list of the compiled steps (csrc/dem_steps.cc), on the contact step's law, sums
// and scratch (dem_contact_core.h): its own header, since only dem_steps uses it.
#pragma once

#include <algorithm>
#include <cstdint>

#include "dem_contact_core.h"

namespace {

// The near list, a second level below the neighbour list (csrc/dem_steps.cc): the listed
// pairs within r_i + r_j + margin at its refresh, in row order, their grains, slots,
// effective masses and radii sums kept in the scratch's first entries (c < near.k).
// Every pair that touches before the next refresh is in it as long as no particle has
// moved more than margin / 2 since (dem_steps bounds the moves by the steps' speeds and
// refreshes before that): each step the law then runs on these pairs alone, without a
// test of every listed pair, and gives the same bits as `member_step` (a near pair that
// doesn't touch gets exactly zero force, lever and history from the law itself, and
// adds exact zeros to the sums, which change none of them).
struct Near {
  int64_t k = 0;  // pairs in the list
};

// The near list's test on the interleaved tables (one cache line a particle): listed
// pairs within r_i + r_j + margin at the minimum image (as the touch pass).
template <typename T>
__attribute__((always_inline)) inline void near_touch_impl(
    int64_t listed, int64_t wn, int64_t n_total, T lx, T lz, T margin,
    const int32_t* __restrict pi, const int32_t* __restrict pj, const int32_t* __restrict ps,
    const T* __restrict part, int32_t* __restrict touch) {
  const T inv_lx = T(1) / lx, inv_lz = T(1) / lz;
  const int32_t wn32 = int32_t(wn), nt = int32_t(n_total);
#pragma omp simd
  for (int64_t p = 0; p < listed; ++p) {
    int32_t i = pi[p], j = pj[p];
    const bool valid = listed_pair(ps[p], wn32, nt, i, j);
    const T* a = part + kPart * i;
    const T* b = part + kPart * j;
    const T reach = (a[4] + b[4]) + margin;
    touch[p] = valid & (image_sq(a[0] - b[0], a[1] - b[1], lx, lz, inv_lx, inv_lz) <
                        reach * reach);
  }
}

#define JSHEAR_NEAR_TOUCH(T)                                                              \
  JSHEAR_CLONES void near_touch(int64_t listed, int64_t wn, int64_t n_total, T lx, T lz,  \
                                T margin, const int32_t* pi, const int32_t* pj,           \
                                const int32_t* ps, const T* part, int32_t* touch) {       \
    near_touch_impl<T>(listed, wn, n_total, lx, lz, margin, pi, pj, ps, part, touch);     \
  }
JSHEAR_NEAR_TOUCH(double)
JSHEAR_NEAR_TOUCH(float)

// The list's test and gather, vectorised as the touch pass (multiversioned).
template <typename T>
__attribute__((always_inline)) inline void near_gather_impl(
    int64_t k, int64_t P, bool friction, const int32_t* __restrict ci,
    const int32_t* __restrict cj, const int32_t* __restrict idx, const T* __restrict part,
    const T* __restrict xi, T* __restrict dx, T* __restrict dz, T* __restrict dvx,
    T* __restrict dvz, T* __restrict rom, T* __restrict xi0, T* __restrict xi1) {
  if (!friction) {
#pragma omp simd
    for (int64_t c = 0; c < k; ++c) {
      const T* a = part + kPart * ci[c];
      const T* b = part + kPart * cj[c];
      dx[c] = a[0] - b[0];
      dz[c] = a[1] - b[1];
      dvx[c] = a[2] - b[2];
      dvz[c] = a[3] - b[3];
    }
    return;
  }
#pragma omp simd
  for (int64_t c = 0; c < k; ++c) {
    const T* a = part + kPart * ci[c];
    const T* b = part + kPart * cj[c];
    const int32_t p = idx[c];
    dx[c] = a[0] - b[0];
    dz[c] = a[1] - b[1];
    dvx[c] = a[2] - b[2];
    dvz[c] = a[3] - b[3];
    rom[c] = a[4] * a[5] + b[4] * b[5];
    xi0[c] = xi[p];
    xi1[c] = xi[P + p];
  }
}

#define JSHEAR_NEAR_GATHER(T)                                                             \
  JSHEAR_CLONES void near_gather(int64_t k, int64_t P, bool friction, const int32_t* ci,  \
                                 const int32_t* cj, const int32_t* idx, const T* part,    \
                                 const T* xi, T* dx, T* dz, T* dvx, T* dvz, T* rom,       \
                                 T* xi0, T* xi1) {                                        \
    near_gather_impl<T>(k, P, friction, ci, cj, idx, part, xi, dx, dz, dvx, dvz, rom,     \
                        xi0, xi1);                                                        \
  }
JSHEAR_NEAR_GATHER(double)
JSHEAR_NEAR_GATHER(float)

// The near list at the tables' positions (m.x ...): the listed pairs within
// r_i + r_j + margin, compacted (branch-free) in list order, then in row order (a stable
// counting sort by the lower index i: within a row, slot = partner order, as member_step's
// step 2). The history of every listed pair outside it is set to zero (it doesn't touch
// now, so the law would give it zero), so that only the near pairs' history is kept up
// to date from here on. m.xi_out must be m.xi (dem_steps updates it in place), and the
// scratch must hold the last refresh's list unless `whole`. `walls`: every listed
// grain-wall pair is kept whatever its distance (the walls then leave the near list's
// clock: dem_steps's Flow).
template <typename T>
void near_refresh(const Law<T>& law, int64_t n, int64_t n_total, int64_t P, int64_t W,
                  T margin, const Member<T>& m, Scratch<T>& sc, Near& near, bool whole,
                  bool walls) {
  const int64_t wn = W * n;
  sc.size(P, n);
  int64_t listed = P;
  while (listed > 0 && m.pair_slot[listed - 1] >= wn) --listed;
  constexpr int64_t kBlock = 256;
  const int32_t nb = int32_t(n), nt = int32_t(n_total);
  int32_t* __restrict found = sc.over;  // list order, before the sort
  int64_t k = 0;
  for (int64_t p0 = 0; p0 < listed; p0 += kBlock) {
    const int64_t len = std::min(kBlock, listed - p0);
    near_touch(len, wn, n_total, law.lx, law.lz, margin, m.pair_i + p0, m.pair_j + p0,
               m.pair_slot + p0, m.part, sc.touch);
    for (int64_t b = 0; b < len; ++b) {
      const int32_t p = int32_t(p0 + b), i = m.pair_i[p], j = m.pair_j[p];
      found[k] = p;
      k += (sc.touch[b] | (walls & (j >= nb))) & (i >= 0) & (i < nb) & (j > i) & (j < nt);
    }
  }
  // The history: the new near pairs' kept (in found's order), every other pair's zero.
  // Since the last refresh only its near pairs' history can be nonzero (`whole`: a
  // refresh after a rebuild, or of another member, zeroes it all).
  if (law.friction) {
    for (int64_t c = 0; c < k; ++c) {
      sc.xo[c] = m.xi[found[c]];
      sc.xo[sc.S + c] = m.xi[P + found[c]];
    }
    if (whole) {
      for (int64_t p = 0; p < 2 * P; ++p) m.xi_out[p] = T(0);
    } else {
      for (int64_t c = 0; c < near.k; ++c) {
        m.xi_out[sc.idx[c]] = T(0);
        m.xi_out[P + sc.idx[c]] = T(0);
      }
    }
    for (int64_t c = 0; c < k; ++c) {
      m.xi_out[found[c]] = sc.xo[c];
      m.xi_out[P + found[c]] = sc.xo[sc.S + c];
    }
  }
  int32_t* __restrict row_start = sc.row_start;
  for (int64_t i = 0; i <= n; ++i) row_start[i] = 0;
  for (int64_t c = 0; c < k; ++c) row_start[m.pair_i[found[c]] + 1] += 1;
  for (int64_t i = 0; i < n; ++i) row_start[i + 1] += row_start[i];
  for (int64_t c = 0; c < k; ++c) {
    const int32_t p = found[c], i = m.pair_i[p], j = m.pair_j[p];
    const int32_t r = row_start[i]++;
    sc.idx[r] = p;
    sc.ci[r] = i;
    sc.cj[r] = j;
    sc.slot[r] = m.pair_slot[p];
    sc.meff[r] = m.meff[p];
    sc.radsum[r] = m.part[kPart * i + 4] + m.part[kPart * j + 4];
  }
  near.k = k;
}

// One contact step on the near list (`near_refresh` made it from these pairs): the law on
// every near pair, the near pairs' new history in place, the sums in row order.
template <typename T>
void near_step(const Law<T>& law, int64_t n, int64_t n_wall, int64_t P, int64_t W,
               const Member<T>& m, Scratch<T>& sc, const Near& near) {
  const int64_t k = near.k;
  PROF_START;
  near_gather(k, P, law.friction, sc.ci, sc.cj, sc.idx, m.part, m.xi, sc.dx, sc.dz, sc.dvx,
              sc.dvz, sc.rom, sc.xi, sc.xi + sc.S);
  PROF_MARK(0);
  const bool excess = run_law(law, k, sc.S, W * n, sc);
  PROF_MARK(2);
  if (law.friction)
    for (int64_t c = 0; c < k; ++c) {
      const int64_t p = sc.idx[c];
      m.xi_out[p] = sc.xo[c];
      m.xi_out[P + p] = sc.xo[sc.S + c];
    }
  PROF_MARK(3);
  sum_forces(law, n, n_wall, k, nullptr, m, sc);
  *m.excess = excess;
  PROF_MARK(4);
}

}  // namespace
