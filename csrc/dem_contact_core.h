// The contact step of one member (jshear.dem.step.jax_contact_step) as C++, shared by
// the FFI handlers of csrc/dem_contact.cc (one contact step a call) and csrc/dem_steps.cc
// (the steps between two rebuilds in one call): the law, the touching pairs' passes and
// the forces' half-list sums (csrc/dem_contact.cc's head comment says how and why).
// Everything is in an anonymous namespace: each file that includes it has its own copy.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include "ffi_batch.h"
#include "periodic.h"
#include "round_even.h"
#include "xla/ffi/api/ffi.h"

#ifdef JSHEAR_PROFILE
#include <chrono>
#include <cstdio>
namespace {
struct Prof {
  double t[5] = {0, 0, 0, 0, 0};
  long calls = 0;
  ~Prof() {
    if (calls)
      std::fprintf(stderr, "PROF calls %ld us/call: touch %.2f gather %.2f law %.2f put %.2f sums %.2f\n",
                   calls, t[0] / calls * 1e6, t[1] / calls * 1e6, t[2] / calls * 1e6,
                   t[3] / calls * 1e6, t[4] / calls * 1e6);
  }
} prof;
inline double now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}
}  // namespace
#define PROF_MARK(k) do { double t1 = now(); prof.t[k] += t1 - t0; t0 = t1; } while (0)
#define PROF_START double t0 = now(); prof.calls++
#else
#define PROF_MARK(k) do {} while (0)
#define PROF_START do {} while (0)
#endif

namespace ffi = xla::ffi;

// The contact law's attributes, one dictionary attribute "law" of every handler that runs
// the law (dem_contact, dem_steps), built by one Python function
// (jshear.dem.kernel.law_attributes) and decoded by XLA FFI's struct decoding.
struct LawAttrs {
  double kn, kt, gamma_n, gamma_t, mu;
  bool limit_damping;
  double dt, lx, lz, max_overlap;
  int64_t n_wall;
  bool friction;
  int64_t width;
};

XLA_FFI_REGISTER_STRUCT_ATTR_DECODING(
    LawAttrs, ::xla::ffi::StructMember<double>("kn"), ::xla::ffi::StructMember<double>("kt"),
    ::xla::ffi::StructMember<double>("gamma_n"), ::xla::ffi::StructMember<double>("gamma_t"),
    ::xla::ffi::StructMember<double>("mu"), ::xla::ffi::StructMember<bool>("limit_damping"),
    ::xla::ffi::StructMember<double>("dt"), ::xla::ffi::StructMember<double>("lx"),
    ::xla::ffi::StructMember<double>("lz"), ::xla::ffi::StructMember<double>("max_overlap"),
    ::xla::ffi::StructMember<int64_t>("n_wall"), ::xla::ffi::StructMember<bool>("friction"),
    ::xla::ffi::StructMember<int64_t>("width"));

namespace {

constexpr int64_t kPart = 8;  // a particle's entries in the interleaved tables (64 bytes)

template <typename T>
struct Law {
  T kn, kt, gamma_n, gamma_t, mu, dt, lx, lz, max_overlap;
  bool limit_damping, friction;
};

// The law in the arrays' dtype (the JAX law's Python constants are weakly typed: they act
// in that dtype).
template <typename T>
Law<T> law_of(const LawAttrs& a) {
  return Law<T>{T(a.kn), T(a.kt), T(a.gamma_n), T(a.gamma_t), T(a.mu), T(a.dt), T(a.lx),
                T(a.lz), T(a.max_overlap), a.limit_damping, a.friction};
}

// Per-member views.
template <typename T>
struct Member {
  const T *x, *z, *vx, *vz, *radius, *omega;
  const T* part;  // the same per particle, 8 apart (x, z, vx, vz, radius, omega): kPart
  const int32_t *pair_i, *pair_j, *pair_slot;
  const T *meff, *xi;
  T *force, *torque, *xi_out, *wall;
  bool *excess;
};

// Scratch of one member's step (reused across calls). The law runs on the touching
// pairs only, gathered into the first entries (c < k) of its arrays. Each array starts
// 576 bytes past a multiple of 4 KiB from the last (stride S): arrays a multiple of
// 4 KiB apart share the L1 cache's sets, and the law's 15 streams then evict each other
// (at 3200 grains, P = 12800 pairs: 100 KiB apart, measured 7x the 800-grain law's time
// for 4x the pairs).
inline int64_t staggered(int64_t count, int64_t elem) {
  const int64_t per_page = 4096 / elem;
  return (count + per_page - 1) / per_page * per_page + 576 / elem;
}

template <typename T>
struct Scratch {
  std::vector<T> buf;
  std::vector<int32_t> ibuf;
  int64_t S = 0;  // the stride of the float arrays (xi's second row at S)
  int32_t *over, *idx, *slot, *touch, *ci, *cj, *order, *row_start;
  T *dx, *dz, *dvx, *dvz, *radsum, *rom, *meff, *xi, *xo, *fx, *fz, *lever;
  T *rdx, *rdz, *ax, *az, *al;
  void size(int64_t P, int64_t n) {
    S = staggered(P + 1, sizeof(T));
    const int64_t Sn = staggered(n, sizeof(T)), SI = staggered(P + 1, 4);
    const size_t need = size_t(16 * S + 3 * Sn);
    if (buf.size() < need) buf.resize(need);
    if (ibuf.size() < size_t(7 * SI + n + 1)) ibuf.resize(7 * SI + n + 1);
    int32_t* q = ibuf.data();
    over = q; idx = over + SI; slot = idx + SI; touch = slot + SI;
    ci = touch + SI; cj = ci + SI; order = cj + SI; row_start = order + SI;
    T* b = buf.data();
    dx = b; dz = dx + S; dvx = dz + S; dvz = dvx + S; radsum = dvz + S; rom = radsum + S;
    meff = rom + S; xi = meff + S; xo = xi + 2 * S; fx = xo + 2 * S; fz = fx + S;
    lever = fz + S; rdx = lever + S; rdz = rdx + S; ax = rdz + S; az = ax + Sn; al = az + Sn;
  }
};

// The law on contiguous arrays, branch-free (every pair computed, the results selected
// as pair_force's jnp.where do), so that the compiler vectorises it and no mispredicted
// branch serialises the pairs' long divide/sqrt chains (3x slower with branches).
template <typename T, bool FRICTION>
__attribute__((always_inline)) inline bool law_pass(const Law<T>& law, int64_t count,
                                                    int64_t S, int64_t wn, Scratch<T>& sc) {
  const int32_t* __restrict pair_slot = sc.slot;
  const T* __restrict meff_ = sc.meff;
  const T* __restrict xi_in = sc.xi;
  T* __restrict xi_out = sc.xo;
  const T kn = law.kn, kt = law.kt, gn = law.gamma_n, gt = law.gamma_t, mu = law.mu;
  const T dt = law.dt, lx = law.lx, lz = law.lz, max_overlap = law.max_overlap;
  const T zero = T(0), one = T(1);
  const bool limit = law.limit_damping, kt_pos = law.kt > zero;
  const T* __restrict dxr = sc.dx;
  const T* __restrict dzr = sc.dz;
  const T* __restrict dvx_ = sc.dvx;
  const T* __restrict dvz_ = sc.dvz;
  const T* __restrict radsum_ = sc.radsum;
  const T* __restrict rom_ = sc.rom;
  T* __restrict pfx = sc.fx;
  T* __restrict pfz = sc.fz;
  T* __restrict plever = sc.lever;
  const int32_t wn32 = int32_t(wn);
  int32_t* __restrict over = sc.over;
#pragma omp simd
  for (int64_t p = 0; p < count; ++p) {
    const T dx = min_image(dxr[p], lx);
    const T dz = min_image(dzr[p], lz);
    const T dvx = dvx_[p], dvz = dvz_[p], radsum = radsum_[p], meff = meff_[p];
    T rsq = dx * dx + dz * dz;
    const bool touching = (rsq < radsum * radsum) & (pair_slot[p] < wn32);
    rsq = touching ? rsq : one;
    const T r = std::sqrt(rsq);
    const T rinv = one / r;
    const T rsqinv = rinv * rinv;
    const T vnnr = dvx * dx + dvz * dz;
    T ccel = kn * (radsum - r) * rinv - meff * gn * vnnr * rsqinv;
    ccel = (limit & (ccel < zero)) ? zero : ccel;  // keeps a NaN, as jnp.maximum
    const T overlap = touching ? radsum - r : zero;
    over[p] = overlap > max_overlap;
    if (!FRICTION) {
      pfx[p] = touching ? dx * ccel : zero;
      pfz[p] = touching ? dz * ccel : zero;
      continue;
    }
    const T vn_scale = vnnr * rsqinv;
    const T vtx = dvx - dx * vn_scale;
    const T vtz = dvz - dz * vn_scale;
    const T wr = rom_[p] * rinv;
    const T vtrx = vtx + dz * wr;
    const T vtrz = vtz - dx * wr;
    T xix = xi_in[p] + vtrx * dt;
    T xiz = xi_in[S + p] + vtrz * dt;
    const bool has_history = (xix * xix + xiz * xiz) != zero;
    const T rsht = (xix * dx + xiz * dz) * rsqinv;
    xix = xix - rsht * dx;
    xiz = xiz - rsht * dz;
    const T damp_x = meff * gt * vtrx;
    const T damp_z = meff * gt * vtrz;
    T fsx = -(kt * xix + damp_x);
    T fsz = -(kt * xiz + damp_z);
    const T fs = std::sqrt(fsx * fsx + fsz * fsz);
    const T fn_cap = mu * std::fabs(ccel * r);
    const bool slide = fs > fn_cap;
    const T scale = slide ? fn_cap / (slide ? fs : one) : one;
    const bool rescale = slide & has_history;
    const T cx = damp_x / kt, cz = damp_z / kt;  // (unused where kt = 0)
    xix = (rescale & kt_pos) ? scale * (xix + cx) - cx : xix;
    xiz = (rescale & kt_pos) ? scale * (xiz + cz) - cz : xiz;
    fsx = slide ? (rescale ? fsx * scale : zero) : fsx;
    fsz = slide ? (rescale ? fsz * scale : zero) : fsz;
    pfx[p] = touching ? dx * ccel + fsx : zero;
    pfz[p] = touching ? dz * ccel + fsz : zero;
    plever[p] = touching ? (dx * fsz - dz * fsx) * rinv : zero;
    xi_out[p] = touching ? xix : zero;
    xi_out[S + p] = touching ? xiz : zero;
  }
  int32_t excess = 0;  // (a separate loop: a bool reduction in the law keeps it scalar)
  for (int64_t p = 0; p < count; ++p) excess |= over[p];
  return excess != 0;
}

// The law pass compiled for several instruction sets, picked at load time for the CPU
// (GCC function multiversioning): the pass is bound by the divider (six divisions and
// two square roots a pair), and AVX-512 divides 8 doubles at a time. No FMA in any of
// them (-ffp-contract=off): every clone gives the same bits.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && !defined(JSHEAR_NO_CLONES)
#define JSHEAR_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define JSHEAR_CLONES
#endif

#define JSHEAR_LAW_PASS(NAME, T, FRICTION)                                               \
  JSHEAR_CLONES bool NAME(const Law<T>& law, int64_t count, int64_t S, int64_t wn,      \
                          Scratch<T>& sc) {                                             \
    return law_pass<T, FRICTION>(law, count, S, wn, sc);                                \
  }
JSHEAR_LAW_PASS(law_pass_f64, double, true)
JSHEAR_LAW_PASS(law_pass_f64_normal, double, false)
JSHEAR_LAW_PASS(law_pass_f32, float, true)
JSHEAR_LAW_PASS(law_pass_f32_normal, float, false)

inline bool run_law(const Law<double>& law, int64_t count, int64_t S, int64_t wn,
                    Scratch<double>& sc) {
  return law.friction ? law_pass_f64(law, count, S, wn, sc)
                      : law_pass_f64_normal(law, count, S, wn, sc);
}
inline bool run_law(const Law<float>& law, int64_t count, int64_t S, int64_t wn,
                    Scratch<float>& sc) {
  return law.friction ? law_pass_f32(law, count, S, wn, sc)
                      : law_pass_f32_normal(law, count, S, wn, sc);
}

// A listed pair's grains, both 0 where the pair is padding or out of range (read, never
// used: the pair is not valid); returns whether it is valid.
__attribute__((always_inline)) inline bool listed_pair(int32_t slot, int32_t wn32, int32_t nt,
                                                       int32_t& i, int32_t& j) {
  const bool valid = slot < wn32;
  i = (valid & (i >= 0) & (i < nt)) ? i : 0;
  j = (valid & (j >= 0) & (j < nt)) ? j : 0;
  return valid;
}

// |d|^2 at the minimum image by round(d * (1 / side)) (the touch pass's image).
template <typename T>
__attribute__((always_inline)) inline T image_sq(T rx, T rz, T lx, T lz, T inv_lx, T inv_lz) {
  const T dx = rx - lx * round_even(rx * inv_lx);
  const T dz = rz - lz * round_even(rz * inv_lz);
  return dx * dx + dz * dz;
}

// Which listed pairs touch: rsq < (r_i + r_j)^2 at the minimum image, as the law tests
// it, with the image's integer round(d / side) taken as round(d * (1 / side)). The two
// differ only where d / side is within rounding of a half-integer, i.e. for grains half
// a box apart, which don't touch (lx >= 3 neighbour cutoffs): for a touching pair the
// image, and so the test, is the law's to the bit. (The law then computes the image
// itself, with the division, for the touching pairs.) Branch-free, so that it
// vectorises; multiversioned as the law pass. (The near list's test, near_touch, is this
// one on the interleaved tables, with r_i + r_j + margin.)
template <typename T>
__attribute__((always_inline)) inline void touch_pass_impl(
    int64_t listed, int64_t wn, int64_t n_total, T lx, T lz, const int32_t* __restrict pi,
    const int32_t* __restrict pj, const int32_t* __restrict ps, const T* __restrict x,
    const T* __restrict z, const T* __restrict radius, T* __restrict rdx,
    T* __restrict rdz, int32_t* __restrict touch) {
  const T inv_lx = T(1) / lx, inv_lz = T(1) / lz;
  const int32_t wn32 = int32_t(wn), nt = int32_t(n_total);
#pragma omp simd
  for (int64_t p = 0; p < listed; ++p) {
    int32_t i = pi[p], j = pj[p];
    const bool valid = listed_pair(ps[p], wn32, nt, i, j);
    const T rx = x[i] - x[j], rz = z[i] - z[j];
    const T radsum = radius[i] + radius[j];
    rdx[p] = rx;
    rdz[p] = rz;
    touch[p] = valid & (image_sq(rx, rz, lx, lz, inv_lx, inv_lz) < radsum * radsum);
  }
}

#define JSHEAR_TOUCH_PASS(NAME, T)                                                        \
  JSHEAR_CLONES void NAME(int64_t listed, int64_t wn, int64_t n_total, T lx, T lz,        \
                          const int32_t* pi, const int32_t* pj, const int32_t* ps,        \
                          const T* x, const T* z, const T* radius, T* rdx, T* rdz,        \
                          int32_t* touch) {                                               \
    touch_pass_impl<T>(listed, wn, n_total, lx, lz, pi, pj, ps, x, z, radius, rdx, rdz,   \
                       touch);                                                            \
  }
JSHEAR_TOUCH_PASS(touch_pass, double)
JSHEAR_TOUCH_PASS(touch_pass, float)

// 4. Forces and torques by the half list of the touching pairs in row order (`order`:
// the pairs' scratch entries in that order; nullptr: they are in it already): each
// pair once, its reaction to its higher index. Grain i gets the reactions of its
// partners k < i (from rows k < i, done before its own) and then its own pairs
// (i, j > i): ascending partner order, the order of jshear.dem.step.row_sum over a
// sorted row (whose other slots add exact zeros, as the pairs that don't touch would
// here): the same bits, so a trajectory does not depend on when the list was rebuilt.
// The walls' reaction: per grain over its wall partners in slot order, then over the
// grains in index order (jshear.dem.step.wall_sums).
template <typename T>
void sum_forces(const Law<T>& law, int64_t n, int64_t n_wall, int64_t k,
                const int32_t* order, const Member<T>& m, Scratch<T>& sc) {
  const T zero = T(0);
  const int32_t nb = int32_t(n);
  T* __restrict ax = sc.ax;
  T* __restrict az = sc.az;
  T* __restrict al = sc.al;
  for (int64_t i = 0; i < n; ++i) {
    ax[i] = zero;
    az[i] = zero;
    al[i] = zero;
  }
  const int32_t top = int32_t(n + n_wall);
  T sbx = zero, sbz = zero, stx = zero, stz = zero;
  T gbx = zero, gbz = zero, gtx = zero, gtz = zero;
  int32_t wall_row = -1;  // the row whose wall sums gbx ... are open
  // Row i's own sums run in registers from ax[i] ... (the reactions of the rows before
  // it) and are stored when the next row starts: the same additions in the same order.
  int32_t row = -1;
  T rx = zero, rz = zero, rl = zero;
  for (int64_t r = 0; r < k; ++r) {
    const int32_t c = order ? order[r] : int32_t(r);
    const int32_t i = sc.ci[c], q = sc.cj[c];
    const T fx = sc.fx[c], fz = sc.fz[c], lv = law.friction ? sc.lever[c] : zero;
    if (i != row) {
      if (row >= 0) {
        ax[row] = rx;
        az[row] = rz;
        al[row] = rl;
      }
      row = i;
      rx = ax[i];
      rz = az[i];
      rl = al[i];
    }
    rx = rx + fx;
    rz = rz + fz;
    rl = rl + lv;
    if (q < nb) {
      ax[q] = ax[q] - fx;
      az[q] = az[q] - fz;
      al[q] = al[q] + lv;
      continue;
    }
    if (i != wall_row) {
      if (wall_row >= 0) {
        sbx = sbx + gbx; sbz = sbz + gbz; stx = stx + gtx; stz = stz + gtz;
      }
      gbx = zero; gbz = zero; gtx = zero; gtz = zero;
      wall_row = i;
    }
    if (q < top) {
      gbx = gbx + fx;
      gbz = gbz + fz;
    } else {
      gtx = gtx + fx;
      gtz = gtz + fz;
    }
  }
  if (row >= 0) {
    ax[row] = rx;
    az[row] = rz;
    al[row] = rl;
  }
  if (wall_row >= 0) {
    sbx = sbx + gbx; sbz = sbz + gbz; stx = stx + gtx; stz = stz + gtz;
  }
  for (int64_t i = 0; i < n; ++i) {
    m.force[2 * i] = ax[i];
    m.force[2 * i + 1] = az[i];
  }
  if (law.friction)
    for (int64_t i = 0; i < n; ++i) m.torque[i] = -m.radius[i] * al[i];
  m.wall[0] = -sbx; m.wall[1] = -sbz; m.wall[2] = -stx; m.wall[3] = -stz;
}

template <typename T>
void member_step(const Law<T>& law, int64_t n, int64_t n_wall, int64_t n_total, int64_t P,
                 int64_t W, const Member<T>& m, Scratch<T>& sc) {
  const int64_t wn = W * n;
  const T zero = T(0);
  sc.size(P, n);
  PROF_START;
  // The listed pairs come first, the list's padding after them.
  int64_t listed = P;
  while (listed > 0 && m.pair_slot[listed - 1] >= wn) --listed;
  // 1. Which pairs touch, and their inputs, compacted in list order (a dense packing
  // lists ~3 pairs for each that touches: the law, bound by its divisions and roots,
  // runs on those only; the others' force, lever and history are exactly zero). In
  // blocks of the list, so that the touch pass's results are read back from L1 (at 3200
  // grains the list's arrays no longer fit in L2).
  constexpr int64_t kBlock = 256;
  int64_t k = 0;
  const int32_t nb = int32_t(n), nt = int32_t(n_total);
  for (int64_t p0 = 0; p0 < listed; p0 += kBlock) {
    const int64_t len = std::min(kBlock, listed - p0);
    touch_pass(len, wn, n_total, law.lx, law.lz, m.pair_i + p0, m.pair_j + p0,
               m.pair_slot + p0, m.x, m.z, m.radius, sc.rdx, sc.rdz, sc.touch);
    for (int64_t b = 0; b < len; ++b) {
      // (a branch here, measured faster than a branch-free compaction and gather)
      const int32_t p = int32_t(p0 + b), i = m.pair_i[p], j = m.pair_j[p];
      if (!(sc.touch[b] & (i >= 0) & (i < nb) & (j > i) & (j < nt))) continue;  // (valid
      sc.idx[k] = p;                                                           // lists'
      sc.ci[k] = i;                                                            // are)
      sc.cj[k] = j;
      sc.dx[k] = sc.rdx[b];
      sc.dz[k] = sc.rdz[b];
      sc.dvx[k] = m.vx[i] - m.vx[j];
      sc.dvz[k] = m.vz[i] - m.vz[j];
      sc.radsum[k] = m.radius[i] + m.radius[j];
      if (law.friction) {
        sc.rom[k] = m.radius[i] * m.omega[i] + m.radius[j] * m.omega[j];
        sc.xi[k] = m.xi[p];
        sc.xi[sc.S + k] = m.xi[P + p];
      }
      sc.meff[k] = m.meff[p];
      sc.slot[k] = m.pair_slot[p];
      ++k;
    }
  }
  PROF_MARK(0);
  // 2. The touching pairs' row order (for step 4): by their lower index i, and within a
  // row in slot (= partner) order. The list holds the pairs in slot-major order (slot s
  // of grain i at s * n + i), so a stable counting sort by i gives it.
  int32_t* __restrict row_start = sc.row_start;
  for (int64_t i = 0; i <= n; ++i) row_start[i] = 0;
  for (int64_t c = 0; c < k; ++c) row_start[sc.ci[c] + 1] += 1;
  for (int64_t i = 0; i < n; ++i) row_start[i + 1] += row_start[i];
  for (int64_t c = 0; c < k; ++c) sc.order[row_start[sc.ci[c]]++] = int32_t(c);
  PROF_MARK(1);
  const bool excess = run_law(law, k, sc.S, wn, sc);  // (xi's rows S apart in the scratch)
  PROF_MARK(2);
  PROF_MARK(3);
  // 3. The new history by pair (exactly zero for the pairs that don't touch).
  if (law.friction) {
    for (int64_t p = 0; p < 2 * P; ++p) m.xi_out[p] = zero;
    for (int64_t c = 0; c < k; ++c) {
      const int64_t p = sc.idx[c];
      m.xi_out[p] = sc.xo[c];
      m.xi_out[P + p] = sc.xo[sc.S + c];
    }
  }
  sum_forces(law, n, n_wall, k, sc.order, m, sc);
  *m.excess = excess;
  PROF_MARK(4);
}

}  // namespace
