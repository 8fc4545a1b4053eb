// The DEM shear steps between two neighbour-list rebuilds as one XLA FFI call for the CPU
// (jshear.dem.compiled_steps): what jshear.dem.step.batched_steps does between two
// rebuilds, and the per-step values the sweep's records are made of, for a batch whose
// members are looped over here ("broadcast_all"). Each member goes on from its own step
// t until its list must be rebuilt (a pair may have come to touch that the list doesn't
// hold: `Flow`'s bound) or the chunk's n_steps are done; the caller rebuilds and calls
// again. Every
// step, as jshear.dem.step (velocity Verlet, LAMMPS's nve/sphere):
//   finish:  the contact step at the drifted positions (dem_contact_core.h), drag,
//            second half kick, time, the top wall's half kick, energies, status, and the
//            step's record row (wall force, energies, top wall height, velocity-profile
//            sums);
//   drift:   (of the next step) half kick with the last forces, drift, wrap, the walls
//            moved, and the rebuild test.
// A member's `need` says where it stands: false after a whole step (its next is a drift),
// true drifted and its list rebuilt since (its next is a finish): every call ends a
// member there, or at the chunk's end. Expressions and their association are those of
// jshear.dem.step, without FMA (-ffp-contract=off); XLA may contract some, and sums its
// reductions (the energies) in another order: agreement to rounding, not to the bit
// (tests/test_compiled_steps.py). The forces keep the partner-order sums, so a trajectory
// does not depend on when the list is rebuilt.
//
// The contact step runs on a near list (attribute margin > 0; dem_near.h's near_refresh
// and near_step): the listed pairs within r_i + r_j + margin, made anew at each call's
// first step and whenever `Flow`'s bound for it reaches the margin. It gives the bits of
// member_step, which tests every listed pair each step (margin = 0). Built with
// -DJSHEAR_PROFILE it prints, at exit, the refreshes, the flows' speeds and the time of
// each part of a step; with -DJSHEAR_AUDIT, the touching pairs the near list missed.
//
// Buffers (a leading batch of M members on every one; updated in place, each output
// aliasing its input):
//   pos, vel, force [M, n, 2]; omega, torque, inertia [M, n] ([M, 0] without friction);
//   radius, mass [M, n]; wall_x0 [M, 2, n_wall]; wall_offset [M, 2]; top_z, top_vz,
//   time [M]; wall_force [M, 2, 2]; xi [M, 2, P] ([M, 0, P]); status [M] int32;
//   pair_i, pair_j, pair_slot [M, P] int32, pair_meff [M, P]; reference [M, n_total, 2]
//   (the list's positions); vw [M]; t [M] int32; need [M] bool;
//   rows [M, n_steps, 7] (wall force bottom x, z, top x, z, ekin, ekin_rot, top_z);
//   profile [M, n_steps, 2, n_bins] (sum of v_x, count per bin; n_bins >= 1, unused
//   where attribute with_profile is false).
// Every buffer's type and shape, and t, are checked before any is read (`check`): a
// mismatch is an invalid-argument error naming the buffer and both shapes.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include "dem_contact_core.h"
#include "dem_near.h"

#if defined(JSHEAR_PROFILE) || defined(JSHEAR_AUDIT)
#include <chrono>
#include <cstdio>
#endif
#ifdef JSHEAR_PROFILE
namespace {
struct NearProf {
  long steps = 0, refreshes = 0, pairs = 0, flows = 0;
  double t[5] = {0, 0, 0, 0, 0};
  double wall = 0, bulk = 0, bulk_rel = 0, reach = 0, reach_wall = 0;  // summed over flows
  long calls = 0, member_calls = 0;
  ~NearProf() {
    if (flows)
      std::fprintf(stderr, "FLOW made %ld times; mean of: wall speed %.3f, fastest bulk grain"
                   " %.3f, fastest relative to the flow %.3f, reach bulk %.3f wall %.3f;"
                   " calls %ld member-calls %ld\n", flows, wall / flows, bulk / flows,
                   bulk_rel / flows, reach / flows, reach_wall / flows, calls, member_calls);
    if (steps)
      std::fprintf(stderr, "NEAR steps %ld refreshes %ld (every %.1f steps) pairs/step %.1f"
                   " us/step: fill %.2f refresh %.2f contact %.2f finish %.2f drift %.2f\n",
                   steps, refreshes, double(steps) / refreshes, double(pairs) / steps,
                   t[0] / steps * 1e6, t[1] / steps * 1e6, t[2] / steps * 1e6,
                   t[3] / steps * 1e6, t[4] / steps * 1e6);
  }
} near_prof;
inline double near_now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}
}  // namespace
#define NEAR_PROF_REFRESH() (near_prof.refreshes++)
#define NEAR_T(k) do { double t1 = near_now(); near_prof.t[k] += t1 - t0; t0 = t1; } while (0)
#define NEAR_T0 double t0 = near_now()
#define NEAR_PROF_STEP(k) (near_prof.steps++, near_prof.pairs += (k))
#else
#define NEAR_PROF_REFRESH() ((void)0)
#define NEAR_PROF_STEP(k) ((void)0)
#define NEAR_T(k) ((void)0)
#define NEAR_T0 ((void)0)
#endif

namespace {

template <typename T>
struct Scene {
  Law<T> law;
  int64_t n, n_wall, n_total, P, W, n_steps, n_bins;
  T pressure, wall_mass, z_bottom, wall_radius, skin, half_skin_sq, drag;
  T margin;  // the near list's (dem_contact_core.h); 0: every step tests the whole list
  bool moves_top, with_profile;
  int32_t bit_non_finite, bit_escaped, bit_excess;
};

// jshear.dem.geometry.wrap: pos - side floor(pos / side), folded into [0, side).
template <typename T>
inline T wrap(T p, T side) {
  const T folded = p - side * std::floor(p / side);
  return folded < T(0) ? folded + side : folded;
}

// One member's views, every pointer into the in-place buffers.
template <typename T>
struct State {
  T *pos, *vel, *omega, *force, *torque, *wall_offset, *top_z, *top_vz, *time, *wall_force,
      *xi;
  const T *radius, *mass, *inertia, *wall_x0, *meff, *reference, *vw;
  int32_t *status, *t;
  const int32_t *pair_i, *pair_j, *pair_slot;
  bool* need;
  T *rows, *profile;
};

// Partner tables of the contact step (jshear.dem.step.partner_tables), and per-call
// arrays for the vectorised passes: each grain's mass and the box side per component of
// the interleaved [n, 2] arrays, the squares of the step's velocities and spins, and the
// profile's bin of each grain.
template <typename T>
struct Tables {
  std::vector<T> buf;
  std::vector<int32_t> ibuf;
  T *x, *z, *vx, *vz, *radius, *omega, *mass2, *side2, *sq, *sq_rot, *flow2, *part;
  int32_t* bin;
  std::vector<T> flow_sums, flow_u;  // make_flow's bins: v_x sums and counts; u
  void size(int64_t nt, int64_t n) {
    const int64_t s = staggered(nt, sizeof(T)), s2 = staggered(2 * n, sizeof(T));
    const size_t need = size_t(7 * s + 4 * s2 + kPart * nt + 64 / sizeof(T));
    if (buf.size() < need) buf.resize(need);
    if (ibuf.size() < size_t(n)) ibuf.resize(n);
    x = buf.data(); z = x + s; vx = z + s; vz = vx + s; radius = vz + s; omega = radius + s;
    sq_rot = omega + s; mass2 = sq_rot + s; side2 = mass2 + s2; sq = side2 + s2;
    flow2 = sq + s2;
    part = flow2 + s2;  // on a 64-byte boundary: a particle's 8 entries, one cache line
    part += ((64 - reinterpret_cast<uintptr_t>(part) % 64) % 64) / sizeof(T);
    bin = ibuf.data();
  }
};

// The vectorised passes over a member's grains, compiled for several instruction sets
// as the contact law (elementwise: every clone gives the same bits; no reduction in
// them, whose order would depend on the vector width).
template <typename T>
__attribute__((always_inline)) inline void kick_drift_impl(
    int64_t n2, T half, T dt, T* __restrict vel, const T* __restrict force,
    const T* __restrict mass2, T* __restrict pos, const T* __restrict side2) {
#pragma omp simd
  for (int64_t k = 0; k < n2; ++k) {
    const T v = vel[k] + half * force[k] / mass2[k];
    vel[k] = v;
    pos[k] = wrap(pos[k] + dt * v, side2[k]);
  }
}

// The largest squared displacement of a grain from its list's position carried by the
// flow (c tau along x; 0 with the absolute clocks, the same bits as pos - ref), at the
// minimum image. A NaN displacement is passed over (as the absolute test's comparison
// did); the step's status flags it.
template <typename T>
__attribute__((always_inline)) inline T moved_impl(int64_t n, T tau, T lx, T lz,
                                                   const T* __restrict pos,
                                                   const T* __restrict ref,
                                                   const T* __restrict flow2) {
  T most = T(0);
#pragma omp simd reduction(max : most)
  for (int64_t i = 0; i < n; ++i) {
    const T dx = min_image((pos[2 * i] - ref[2 * i]) - flow2[2 * i] * tau, lx);
    const T dz = min_image(pos[2 * i + 1] - ref[2 * i + 1], lz);
    const T d = dx * dx + dz * dz;
    most = d > most ? d : most;
  }
  return most;
}

template <typename T>
__attribute__((always_inline)) inline void drag_kick_impl(
    int64_t n2, T half, T drag, T* __restrict vel, T* __restrict force,
    const T* __restrict mass2, T* __restrict sq) {
#pragma omp simd
  for (int64_t k = 0; k < n2; ++k) {
    const T f = force[k] - (mass2[k] * drag) * vel[k];
    force[k] = f;
    const T v = vel[k] + half * f / mass2[k];
    vel[k] = v;
    sq[k] = v * v;
  }
}

template <typename T>
__attribute__((always_inline)) inline void spin_kick_impl(
    int64_t n, T half, T* __restrict omega, const T* __restrict torque,
    const T* __restrict inertia, T* __restrict sq_rot) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    const T w = omega[i] + half * torque[i] / inertia[i];
    omega[i] = w;
    sq_rot[i] = inertia[i] * w * w;
  }
}

template <typename T>
__attribute__((always_inline)) inline void bins_impl(int64_t n, const T* __restrict pos,
                                                     T z_lo, T z_hi, int32_t n_bins,
                                                     int32_t* __restrict bin) {
  const T nb = T(n_bins);
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    const T rel = (pos[2 * i + 1] - z_lo) / (z_hi - z_lo);
    const T f = std::floor(rel * nb);
    // jnp.clip(floor(rel n_bins).astype(int32), 0, n_bins - 1); NaN to 0
    bin[i] = f >= T(0) ? (f < nb ? int32_t(f) : n_bins - 1) : 0;
  }
}

#define JSHEAR_STEP_PASSES(T)                                                              \
  JSHEAR_CLONES void kick_drift_pass(int64_t n2, T half, T dt, T* vel, const T* force,      \
                                     const T* mass2, T* pos, const T* side2) {              \
    kick_drift_impl<T>(n2, half, dt, vel, force, mass2, pos, side2);                        \
  }                                                                                         \
  JSHEAR_CLONES T moved_pass(int64_t n, T tau, T lx, T lz, const T* pos, const T* ref,     \
                             const T* flow2) {                                              \
    return moved_impl<T>(n, tau, lx, lz, pos, ref, flow2);                                  \
  }                                                                                         \
  JSHEAR_CLONES void drag_kick_pass(int64_t n2, T half, T drag, T* vel, T* force,           \
                                    const T* mass2, T* sq) {                                \
    drag_kick_impl<T>(n2, half, drag, vel, force, mass2, sq);                               \
  }                                                                                         \
  JSHEAR_CLONES void spin_kick_pass(int64_t n, T half, T* omega, const T* torque,           \
                                    const T* inertia, T* sq_rot) {                          \
    spin_kick_impl<T>(n, half, omega, torque, inertia, sq_rot);                             \
  }                                                                                         \
  JSHEAR_CLONES void bins_pass(int64_t n, const T* pos, T z_lo, T z_hi, int32_t n_bins,     \
                               int32_t* bin) {                                              \
    bins_impl<T>(n, pos, z_lo, z_hi, n_bins, bin);                                          \
  }
JSHEAR_STEP_PASSES(double)
JSHEAR_STEP_PASSES(float)

// The tables' entries that a call's steps don't change: radii, the wall grains' spin
// (none) and x velocity, the bottom wall's height and z velocity, each grain's mass per
// component and the box side per component (of the [n, 2] arrays).
template <typename T>
void fill_constants(const Scene<T>& sc, const State<T>& s, Tables<T>& tb) {
  const int64_t n = sc.n, nw = sc.n_wall;
  for (int64_t i = 0; i < n; ++i) {
    tb.radius[i] = s.radius[i];
    tb.mass2[2 * i] = tb.mass2[2 * i + 1] = s.mass[i];
    tb.side2[2 * i] = sc.law.lx;
    tb.side2[2 * i + 1] = sc.law.lz;
  }
  for (int64_t q = n; q < sc.n_total; ++q) {
    const bool bottom = q < n + nw;
    tb.radius[q] = sc.wall_radius;
    tb.omega[q] = T(0);
    tb.vx[q] = bottom ? *s.vw : -*s.vw;
    if (bottom) {
      tb.z[q] = sc.z_bottom;
      tb.vz[q] = T(0);
    }
  }
  for (int64_t q = 0; q < sc.n_total; ++q) {
    T* e = tb.part + kPart * q;
    e[4] = tb.radius[q];
    e[6] = e[7] = T(0);
    if (q >= n) {
      e[1] = tb.z[q]; e[2] = tb.vx[q]; e[3] = tb.vz[q]; e[5] = T(0);
    }
  }
}

// The moving entries at the step's positions and velocities: the interleaved table of
// the near list's step (margin > 0), or the arrays of member_step's.
template <typename T>
void fill_tables(const Scene<T>& sc, const State<T>& s, bool friction, Tables<T>& tb) {
  const int64_t n = sc.n, nw = sc.n_wall;
  const T lx = sc.law.lx;
  if (sc.margin > T(0)) {
    T* __restrict part = tb.part;
    const T* __restrict pos = s.pos;
    const T* __restrict vel = s.vel;
    for (int64_t i = 0; i < n; ++i) {
      T* e = part + kPart * i;
      e[0] = pos[2 * i];
      e[1] = pos[2 * i + 1];
      e[2] = vel[2 * i];
      e[3] = vel[2 * i + 1];
      e[5] = friction ? s.omega[i] : T(0);
    }
    for (int64_t w = 0; w < 2; ++w)
      for (int64_t k = 0; k < nw; ++k)
        part[kPart * (n + w * nw + k)] =
            floored_mod(s.wall_x0[w * nw + k] + s.wall_offset[w], lx);
    for (int64_t k = 0; k < nw; ++k) {
      part[kPart * (n + nw + k) + 1] = *s.top_z;
      part[kPart * (n + nw + k) + 3] = *s.top_vz;
    }
    return;
  }
  for (int64_t i = 0; i < n; ++i) {
    tb.x[i] = s.pos[2 * i];
    tb.z[i] = s.pos[2 * i + 1];
    tb.vx[i] = s.vel[2 * i];
    tb.vz[i] = s.vel[2 * i + 1];
    tb.omega[i] = friction ? s.omega[i] : T(0);
  }
  for (int64_t w = 0; w < 2; ++w)
    for (int64_t k = 0; k < nw; ++k)
      tb.x[n + w * nw + k] = floored_mod(s.wall_x0[w * nw + k] + s.wall_offset[w], lx);
  for (int64_t k = 0; k < nw; ++k) {
    tb.z[n + nw + k] = *s.top_z;
    tb.vz[n + nw + k] = *s.top_vz;
  }
}

// A sum in a fixed association: 8 running sums (sum l takes the terms l, l + 8, ...),
// then added pairwise. The same bits on every instruction set (a vectorised reduction's
// order would follow the vector width), and 8 dependency chains instead of one.
template <typename T, typename F>
inline T sum8(int64_t n, F term) {
  T acc[8] = {T(0), T(0), T(0), T(0), T(0), T(0), T(0), T(0)};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int l = 0; l < 8; ++l) acc[l] = acc[l] + term(i + l);
  for (int l = 0; i < n; ++i, ++l) acc[l] = acc[l] + term(i);
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

// jshear.dem.step.top_accel.
template <typename T>
inline T top_accel(const Scene<T>& sc, const State<T>& s) {
  const T f = s.wall_force[3] - sc.pressure * sc.law.lx - sc.wall_mass * sc.drag * *s.top_vz;
  return f / sc.wall_mass;
}

// The lists' clocks in the flow's frame (docs/design.md, "The compiled steps' lists in the
// flow's frame").
// From a rebuild on, each particle q has a reference velocity c_q along x: a bulk grain
// the reference flow u(z) at its height then (piecewise linear through the mean v_x of
// bins of about kFlowBin d, constant beyond the outer bins' centres), a wall grain its
// wall's exact +-v_w; its displacement delta_q is measured from c_q tau (tau: the time
// since the rebuild). Two particles that can touch before the next rebuild had heights
// within r_list = 2 max(r_max, r_wall) + skin at the rebuild (while every |delta| <
// skin / 2), so |c_i - c_j| <= reach_bulk for two grains (u's range over any window of
// r_list) and <= reach_wall for a grain and a wall grain (|+-v_w - c_i| over the grains
// within r_list of that wall), and their relative move since the rebuild is at most
// reach tau + |delta_i| + |delta_j|. The list holds every touching pair while
// 2 D_bulk + reach_bulk tau <= skin and D_bulk + D_wall + reach_wall tau <= skin
// (D: the largest |delta| of the grains, of the wall grains). The near list keeps every
// listed grain-wall pair, so it holds every touching pair while the bulk's half holds
// with its margin, the steps' bound on a grain's |delta| since its refresh (travel) and
// the time since it. `on` false (a call's first interval, whose rebuild came before the call;
// no walls; a non-finite flow): c = 0, reach = 0 and the absolute clocks.
constexpr double kFlowBin = 1.0;
constexpr int64_t kFlowBinsMax = 4096;

template <typename T>
struct Flow {
  bool on = false;
  T reach_bulk = T(0), reach_wall = T(0), tau = T(0), tau_near = T(0);
};

// The bound above for two bulk grains: their largest |delta| (or its bound) d and the
// time since the list was made, against its budget (the skin, or the near list's margin).
template <typename T>
inline bool bulk_within(const Flow<T>& fl, T d, T tau, T budget) {
  return T(2) * d + fl.reach_bulk * tau < budget;
}

// The absolute clocks: no flow (c = 0, reaches 0).
template <typename T>
void no_flow(int64_t n, Tables<T>& tb, Flow<T>& fl) {
  fl = Flow<T>();
  for (int64_t k = 0; k < 2 * n; ++k) tb.flow2[k] = T(0);
}

// The flow of a member whose list was just rebuilt at its positions (tb.flow2: c at the x
// entries of the [n, 2] layout, 0 at the z ones).
template <typename T>
void make_flow(const Scene<T>& sc, const State<T>& s, Tables<T>& tb, Flow<T>& fl) {
  const int64_t n = sc.n;
  no_flow(n, tb, fl);
  const T z0 = sc.z_bottom, z1 = *s.top_z, vw = *s.vw, height = z1 - z0;
  if (!sc.n_wall || n == 0 || !(height > T(0)) || !std::isfinite(height) ||
      !std::isfinite(vw))
    return;
  const int64_t nb = std::max<int64_t>(
      1, std::min<int64_t>(kFlowBinsMax, int64_t(double(height) / kFlowBin)));
  const T w = height / T(nb);
  std::vector<T>& sum = tb.flow_sums;
  std::vector<T>& u = tb.flow_u;  // u at the bins' centres z0 + (b + 1/2) w
  sum.assign(2 * nb, T(0));
  T* count = sum.data() + nb;
  for (int64_t i = 0; i < n; ++i) {
    const T f = std::floor((s.pos[2 * i + 1] - z0) / w);
    const int64_t b = f >= T(0) ? (f < T(nb) ? int64_t(f) : nb - 1) : 0;  // NaN to 0
    sum[b] = sum[b] + s.vel[2 * i];
    count[b] = count[b] + T(1);
  }
  u.assign(nb, T(0));
  int64_t first = -1;
  for (int64_t b = 0; b < nb; ++b)
    if (count[b] > T(0)) {
      u[b] = sum[b] / count[b];
      if (first < 0) first = b;
    } else if (b > 0) {
      u[b] = u[b - 1];  // an empty bin: its lower neighbour's value
    }
  for (int64_t b = 0; b < first; ++b) u[b] = u[first];
  T r_max = sc.wall_radius;
  for (int64_t i = 0; i < n; ++i) r_max = std::max(r_max, s.radius[i]);
  const T r_list = T(2) * r_max + sc.skin;
  // u's range over a window of r_list starting in the segment [b, b + 1]: within the
  // knots b .. l, l the first knot at or above the segment's end + r_list.
  T reach = T(0);
  for (int64_t b = 0; b + 1 < nb; ++b) {
    T lo = std::min(u[b], u[b + 1]), hi = std::max(u[b], u[b + 1]);
    const T end = (T(b) + T(1.5)) * w + r_list;
    for (int64_t l = b + 1; l + 1 < nb && (T(l) + T(0.5)) * w < end; ++l) {
      lo = std::min(lo, u[l + 1]);
      hi = std::max(hi, u[l + 1]);
    }
    reach = std::max(reach, hi - lo);
  }
  T reach_wall = T(0);
  for (int64_t i = 0; i < n; ++i) {
    const T g = (s.pos[2 * i + 1] - z0) / w - T(0.5);  // in bin centres
    const int64_t k = g >= T(0) ? (g < T(nb - 1) ? int64_t(std::floor(g)) : nb - 1) : 0;
    T c;
    if (!(g > T(0))) {
      c = u[0];
    } else if (k + 1 >= nb) {
      c = u[nb - 1];
    } else {
      const T f = g - T(k);
      c = u[k] + (u[k + 1] - u[k]) * (f > T(0) ? (f < T(1) ? f : T(1)) : T(0));
    }
    tb.flow2[2 * i] = c;
    const T z = s.pos[2 * i + 1];
    if (z - z0 <= r_list) reach_wall = std::max(reach_wall, std::fabs(vw - c));
    if (z1 - z <= r_list) reach_wall = std::max(reach_wall, std::fabs(-vw - c));
  }
  if (!std::isfinite(reach) || !std::isfinite(reach_wall)) return no_flow(n, tb, fl);
  fl.on = true;
  fl.reach_bulk = reach;
  fl.reach_wall = reach_wall;
#ifdef JSHEAR_PROFILE
  near_prof.flows++;
  near_prof.wall += double(std::fabs(vw));
  near_prof.reach += double(reach);
  near_prof.reach_wall += double(reach_wall);
  double bulk = 0, rel = 0;
  for (int64_t i = 0; i < n; ++i) {
    const double vx = s.vel[2 * i], vz = s.vel[2 * i + 1], dx = vx - tb.flow2[2 * i];
    bulk = std::max(bulk, vx * vx + vz * vz);
    rel = std::max(rel, dx * dx + vz * vz);
  }
  near_prof.bulk += std::sqrt(bulk);
  near_prof.bulk_rel += std::sqrt(rel);
#endif
}

// jshear.dem.step.kick_drift, then drift's rebuild test (Flow: a particle, walls
// included, moved more than skin / 2 from the list's positions, at the minimum image,
// with the absolute clocks; the bound's two halves in the flow's frame). `travel` grows by
// the drift's bound on a grain's move relative to its flow: dt times the largest such
// speed (with the absolute clocks, the walls' speed too).
template <typename T>
bool drift(const Scene<T>& sc, const State<T>& s, bool friction, Tables<T>& tb, Flow<T>& fl,
           T& travel) {
  const int64_t n = sc.n, nw = sc.n_wall;
  const T dt = sc.law.dt, half = T(0.5) * dt, lx = sc.law.lx, lz = sc.law.lz;
  kick_drift_pass(2 * n, half, dt, s.vel, s.force, tb.mass2, s.pos, tb.side2);
  if (friction) spin_kick_pass(n, half, s.omega, s.torque, s.inertia, tb.sq_rot);
  if (sc.moves_top) *s.top_vz = *s.top_vz + T(0.5) * dt * top_accel(sc, s);
  if (sc.margin > T(0)) {
    T v2 = nw && !fl.on ? *s.vw * *s.vw + *s.top_vz * *s.top_vz : T(0);
    const T* __restrict vel = s.vel;
    const T* __restrict flow2 = tb.flow2;
#pragma omp simd reduction(max : v2)
    for (int64_t i = 0; i < n; ++i) {
      const T gx = vel[2 * i] - flow2[2 * i];
      const T g = gx * gx + vel[2 * i + 1] * vel[2 * i + 1];
      v2 = g > v2 ? g : v2;
    }
    travel = travel + dt * std::sqrt(v2);
  }
  *s.top_z = *s.top_z + dt * *s.top_vz;
  s.wall_offset[0] = s.wall_offset[0] + dt * *s.vw;
  s.wall_offset[1] = s.wall_offset[1] + dt * -*s.vw;
  if (fl.on) {
    fl.tau = fl.tau + dt;
    fl.tau_near = fl.tau_near + dt;
  }
  const T d2_bulk = moved_pass(n, fl.tau, lx, lz, s.pos, s.reference, tb.flow2);
  T d2_wall = T(0);
  for (int64_t w = 0; w < 2 && nw; ++w) {
    const T zw = w == 0 ? sc.z_bottom : *s.top_z;
    const T shift = fl.on ? (w == 0 ? *s.vw : -*s.vw) * fl.tau : T(0);
    for (int64_t k = 0; k < nw; ++k) {
      const int64_t q = n + w * nw + k;
      const T dx = min_image((floored_mod(s.wall_x0[w * nw + k] + s.wall_offset[w], lx) -
                              s.reference[2 * q]) - shift, lx);
      const T dz = min_image(zw - s.reference[2 * q + 1], lz);
      d2_wall = std::max(d2_wall, dx * dx + dz * dz);
    }
  }
  // (a NaN displacement is passed over by the maxima, as by the absolute test's
  // comparisons before them; the step's status flags it)
  if (!fl.on) return d2_bulk > sc.half_skin_sq || d2_wall > sc.half_skin_sq;
  const T budget = sc.skin * T(0.999), d_bulk = std::sqrt(d2_bulk);
  return !(bulk_within(fl, d_bulk, fl.tau, budget) &&
           d_bulk + std::sqrt(d2_wall) + fl.reach_wall * fl.tau < budget);
}

// jshear.dem.step.force_kick at step t (after the contact step), its record row and
// velocity-profile sums (jshear.dem.records, jshear.observables.profile_sums).
template <typename T>
void finish(const Scene<T>& sc, const State<T>& s, bool friction, bool excess, int64_t t,
            Tables<T>& tb) {
  const int64_t n = sc.n;
  const T dt = sc.law.dt, half = T(0.5) * dt;
  drag_kick_pass(2 * n, half, sc.drag, s.vel, s.force, tb.mass2, tb.sq);
  T ekin = T(0), ekin_rot = T(0);
  ekin = sum8<T>(n, [&](int64_t i) { return s.mass[i] * (tb.sq[2 * i] + tb.sq[2 * i + 1]); });
  if (friction) {
    spin_kick_pass(n, half, s.omega, s.torque, s.inertia, tb.sq_rot);
    ekin_rot = sum8<T>(n, [&](int64_t i) { return tb.sq_rot[i]; });
  }
  *s.time = *s.time + dt;
  if (sc.moves_top) *s.top_vz = *s.top_vz + T(0.5) * dt * top_accel(sc, s);
  ekin = T(0.5) * ekin;
  ekin_rot = T(0.5) * ekin_rot;
  bool escaped = false;
  if (sc.n_wall) {
    const T lo = sc.z_bottom, hi = *s.top_z;
    for (int64_t i = 0; i < n; ++i) {
      const T z = s.pos[2 * i + 1];
      escaped |= (z < lo) | (z > hi);
    }
  }
  int32_t code = *s.status;
  if (!(std::isfinite(ekin + ekin_rot) && std::isfinite(*s.top_z))) code |= sc.bit_non_finite;
  if (escaped) code |= sc.bit_escaped;
  if (excess) code |= sc.bit_excess;
  *s.status = code;
  T* row = s.rows + t * 7;
  for (int c = 0; c < 4; ++c) row[c] = s.wall_force[c];
  row[4] = ekin;
  row[5] = ekin_rot;
  row[6] = *s.top_z;
  if (!sc.with_profile) return;
  T* vx_sum = s.profile + t * 2 * sc.n_bins;
  T* count = vx_sum + sc.n_bins;
  for (int64_t b = 0; b < sc.n_bins; ++b) vx_sum[b] = count[b] = T(0);
  bins_pass(n, s.pos, sc.z_bottom + sc.wall_radius, *s.top_z - sc.wall_radius,
            int32_t(sc.n_bins), tb.bin);
  for (int64_t i = 0; i < n; ++i) {
    const int32_t b = tb.bin[i];
    vx_sum[b] = vx_sum[b] + s.vel[2 * i];
    count[b] = count[b] + T(1);
  }
}

#ifdef JSHEAR_AUDIT
// A check for tests of the lists' clocks (built with -DJSHEAR_AUDIT): every touching pair
// of the step, found by testing all pairs, must be in the near list; the misses are
// counted and printed at exit.
struct Audit {
  long steps = 0, touching = 0, missed = 0;
  ~Audit() {
    std::fprintf(stderr, "AUDIT steps %ld touching %ld missed %ld\n", steps, touching, missed);
  }
} audit;

template <typename T>
void audit_near(const Scene<T>& sc, const Tables<T>& tb, const Scratch<T>& scratch,
                const Near& near) {
  const int64_t n = sc.n, nt = sc.n_total;
  std::vector<char> in(size_t(n * nt), 0);
  for (int64_t c = 0; c < near.k; ++c) in[size_t(scratch.ci[c] * nt + scratch.cj[c])] = 1;
  const T lx = sc.law.lx, lz = sc.law.lz;
  audit.steps++;
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = i + 1; j < nt; ++j) {
      const T* a = tb.part + kPart * i;
      const T* b = tb.part + kPart * j;
      const T r = a[4] + b[4];
      if (image_sq(a[0] - b[0], a[1] - b[1], lx, lz, T(1) / lx, T(1) / lz) < r * r) {
        audit.touching++;
        audit.missed += !in[size_t(i * nt + j)];
      }
    }
}
#endif

// One member: from its step t until a rebuild is due or the chunk is done.
template <typename T>
void member_steps(const Scene<T>& sc, const State<T>& s, Scratch<T>& scratch, Tables<T>& tb,
                  Near& near) {
  const bool friction = sc.law.friction;
  int64_t t = *s.t;
  if (t >= sc.n_steps) {
    *s.need = false;
    return;
  }
  tb.size(sc.n_total, sc.n);
  fill_constants(sc, s, tb);
  // (the near list is made anew below: this drift is before it)
  T travel = T(0);
  Flow<T> fl;
  if (*s.need) {  // the list was just rebuilt here: its clocks in the flow's frame
    make_flow(sc, s, tb, fl);
  } else {  // after a whole step, a list made before this call: the absolute clocks
    no_flow(sc.n, tb, fl);
    if (drift(sc, s, friction, tb, fl, travel)) {  // drift first
      *s.need = true;
      return;
    }
  }
  *s.need = false;
  Member<T> m;
  m.x = tb.x; m.z = tb.z; m.vx = tb.vx; m.vz = tb.vz; m.radius = tb.radius;
  m.omega = tb.omega; m.part = tb.part;
  m.pair_i = s.pair_i; m.pair_j = s.pair_j; m.pair_slot = s.pair_slot; m.meff = s.meff;
  m.xi = s.xi;
  m.force = s.force; m.torque = friction ? s.torque : nullptr;
  m.xi_out = friction ? s.xi : nullptr; m.wall = s.wall_force;
  bool excess = false;
  m.excess = &excess;
  // Below this bound no pair outside the near list can have come to touch (Flow); the
  // factor keeps the test clear of the bound's rounding.
  const T refresh_at = sc.margin * T(0.999);
  bool fresh = false;
  NEAR_T0;
  for (;;) {
    fill_tables(sc, s, friction, tb);
    NEAR_T(0);
    if (sc.margin <= T(0)) {
      member_step<T>(sc.law, sc.n, sc.n_wall, sc.n_total, sc.P, sc.W, m, scratch);
    } else {
      // (with the flow's clocks every listed wall pair is in the near list: the bulk's
      // bound alone; with the absolute ones, the walls' speed is in the travel)
      if (!fresh || !bulk_within(fl, travel, fl.tau_near, refresh_at)) {
        near_refresh<T>(sc.law, sc.n, sc.n_total, sc.P, sc.W, sc.margin, m, scratch, near,
                        !fresh, fl.on);
        NEAR_PROF_REFRESH();
        travel = T(0);
        fl.tau_near = T(0);
        fresh = true;
      }
      NEAR_T(1);
      near_step<T>(sc.law, sc.n, sc.n_wall, sc.P, sc.W, m, scratch, near);
    }
#ifdef JSHEAR_AUDIT
    if (sc.margin > T(0)) audit_near(sc, tb, scratch, near);
#endif
    NEAR_PROF_STEP(near.k);
    NEAR_T(2);
    finish(sc, s, friction, excess, t, tb);
    NEAR_T(3);
    ++t;
    if (t >= sc.n_steps) break;
    const bool moved = drift(sc, s, friction, tb, fl, travel);
    NEAR_T(4);
    if (moved) {
      *s.need = true;
      break;
    }
  }
  *s.t = int32_t(t);
}

// The updated buffers, in the order of the outputs that alias them (jshear.dem.
// compiled_steps.UPDATED, then t, need, rows and profile).
enum Updated : int {
  kPos, kVel, kOmega, kForce, kTorque, kWallOffset, kTopZ, kTopVz, kTime, kWallForce, kXi,
  kStatus, kT, kNeed, kRows, kProfile, kUpdated
};

struct Buffers {
  ffi::AnyBuffer pos, vel, omega, force, torque, radius, mass, inertia, wall_x0, wall_offset,
      top_z, top_vz, time, wall_force, xi, status, pair_i, pair_j, pair_slot, meff, reference,
      vw, t, need, rows, profile;
};

// Every buffer's type and shape, and each member's step t, checked before any is read:
// the batch and n from pos [M, n, 2], P from pair_i [M, P], the rest from the attributes.
// Sets the scene's n, n_total and P.
template <typename T>
ffi::Error check(Scene<T>& sc, const Buffers& in, ffi::Result<ffi::AnyBuffer>* out,
                 ffi::DataType F) {
  constexpr const char* who = "dem_steps";
  const auto I = ffi::DataType::S32, B = ffi::DataType::PRED;
  if (sc.n_wall < 0 || sc.W < 0 || sc.n_steps < 1 || sc.n_bins < 1)
    return ffi::Error::InvalidArgument(
        "dem_steps: n_wall and width must be >= 0, n_steps and n_bins >= 1");
  if (!(std::isfinite(sc.margin) && sc.margin >= T(0)))
    return ffi::Error::InvalidArgument("dem_steps: margin must be finite and >= 0, got " +
                                       std::to_string(double(sc.margin)));
  const Batch batch = batch_of(in.pos, 2);
  sc.n = dim_from_end(in.pos, 1);
  sc.P = dim_from_end(in.pair_i, 0);
  sc.n_total = sc.n + 2 * sc.n_wall;
  const int64_t n = sc.n, P = sc.P, nw = sc.n_wall, ns = sc.n_steps;
  const int64_t n_rot = sc.law.friction ? n : 0, n_xi = sc.law.friction ? 2 : 0;
  struct Want {
    const char* name;
    const ffi::AnyBuffer& b;
    ffi::DataType type;
    Dims member;
  };
  // The updated buffers, in the order of the outputs that alias them, then the rest.
  const Want wants[] = {
      {"pos", in.pos, F, {n, 2}},          {"vel", in.vel, F, {n, 2}},
      {"omega", in.omega, F, {n_rot}},     {"force", in.force, F, {n, 2}},
      {"torque", in.torque, F, {n_rot}},   {"wall_offset", in.wall_offset, F, {2}},
      {"top_z", in.top_z, F, {}},          {"top_vz", in.top_vz, F, {}},
      {"time", in.time, F, {}},            {"wall_force", in.wall_force, F, {2, 2}},
      {"xi", in.xi, F, {n_xi, P}},         {"status", in.status, I, {}},
      {"t", in.t, I, {}},                  {"need", in.need, B, {}},
      {"rows", in.rows, F, {ns, 7}},       {"profile", in.profile, F, {ns, 2, sc.n_bins}},
      {"radius", in.radius, F, {n}},       {"mass", in.mass, F, {n}},
      {"inertia", in.inertia, F, {n_rot}}, {"wall_x0", in.wall_x0, F, {2, nw}},
      {"pair_i", in.pair_i, I, {P}},       {"pair_j", in.pair_j, I, {P}},
      {"pair_slot", in.pair_slot, I, {P}}, {"pair_meff", in.meff, F, {P}},
      {"reference", in.reference, F, {sc.n_total, 2}}, {"vw", in.vw, F, {}}};
  JSHEAR_CHECK(check_buffer(who, "pair_i", in.pair_i, I, batch, {P}));  // P's, first
  for (const auto& w : wants) JSHEAR_CHECK(check_buffer(who, w.name, w.b, w.type, batch, w.member));
  for (int k = 0; k < kUpdated; ++k) {
    const std::string name = std::string(wants[k].name) + " (result)";
    JSHEAR_CHECK(check_buffer(who, name.c_str(), *out[k], wants[k].type, batch, wants[k].member));
  }
  // t indexes the records: a member's next step, n_steps where it is done.
  const int32_t* t = in.t.reinterpret_data<int32_t>();
  for (int64_t k = 0; k < batch.members; ++k)
    if (t[k] < 0 || t[k] > ns)
      return ffi::Error::InvalidArgument(
          "dem_steps: t of member " + std::to_string(k) + " is " + std::to_string(t[k]) +
          ", outside [0, n_steps = " + std::to_string(ns) + "]");
  return ffi::Error::Success();
}

template <typename T>
ffi::Error run(const Scene<T>& scene_in, const Buffers& in, ffi::Result<ffi::AnyBuffer>* out,
               ffi::DataType dtype) {
  Scene<T> sc = scene_in;
  JSHEAR_CHECK(check(sc, in, out, dtype));
  const int64_t M = batch_of(in.pos, 2).members;
  thread_local Scratch<T> scratch;
  thread_local Tables<T> tables;
  thread_local Near near;
  // Outputs alias their inputs (jshear.dem.compiled_steps): write through the outputs.
  auto f = [&](int k, int64_t size) { return out[k]->template reinterpret_data<T>() + size; };
  auto g = [&](int k, int64_t size) {
    return out[k]->template reinterpret_data<int32_t>() + size;
  };
  const int64_t n = sc.n, nw = sc.n_wall, P = sc.P;
  const int64_t n_rot = sc.law.friction ? n : 0, n_xi = sc.law.friction ? 2 * P : 0;
#ifdef JSHEAR_PROFILE
  near_prof.calls++;
  near_prof.member_calls += M;
#endif
  for (int64_t k = 0; k < M; ++k) {
    State<T> s;
    s.pos = f(kPos, k * 2 * n); s.vel = f(kVel, k * 2 * n); s.omega = f(kOmega, k * n_rot);
    s.force = f(kForce, k * 2 * n); s.torque = f(kTorque, k * n_rot);
    s.wall_offset = f(kWallOffset, k * 2); s.top_z = f(kTopZ, k); s.top_vz = f(kTopVz, k);
    s.time = f(kTime, k); s.wall_force = f(kWallForce, k * 4); s.xi = f(kXi, k * n_xi);
    s.status = g(kStatus, k); s.t = g(kT, k); s.rows = f(kRows, k * 7 * sc.n_steps);
    s.profile = f(kProfile, k * 2 * sc.n_steps * sc.n_bins);
    s.radius = in.radius.reinterpret_data<T>() + k * n;
    s.mass = in.mass.reinterpret_data<T>() + k * n;
    s.inertia = in.inertia.reinterpret_data<T>() + k * n_rot;
    s.wall_x0 = in.wall_x0.reinterpret_data<T>() + k * 2 * nw;
    s.meff = in.meff.reinterpret_data<T>() + k * P;
    s.reference = in.reference.reinterpret_data<T>() + k * 2 * sc.n_total;
    s.vw = in.vw.reinterpret_data<T>() + k;
    s.pair_i = in.pair_i.reinterpret_data<int32_t>() + k * P;
    s.pair_j = in.pair_j.reinterpret_data<int32_t>() + k * P;
    s.pair_slot = in.pair_slot.reinterpret_data<int32_t>() + k * P;
    s.need = out[kNeed]->template reinterpret_data<bool>() + k;
    member_steps<T>(sc, s, scratch, tables, near);
  }
  return ffi::Error::Success();
}

ffi::Error dem_steps_impl(
    const LawAttrs& law, int64_t n_steps, int64_t n_bins, bool with_profile, double pressure,
    double wall_mass, double z_bottom, double wall_radius, double skin, double drag,
    bool moves_top, double margin, int64_t bit_non_finite, int64_t bit_escaped, int64_t bit_excess,
    ffi::AnyBuffer pos, ffi::AnyBuffer vel, ffi::AnyBuffer omega, ffi::AnyBuffer force,
    ffi::AnyBuffer torque, ffi::AnyBuffer wall_offset, ffi::AnyBuffer top_z,
    ffi::AnyBuffer top_vz, ffi::AnyBuffer time, ffi::AnyBuffer wall_force, ffi::AnyBuffer xi,
    ffi::AnyBuffer status, ffi::AnyBuffer t, ffi::AnyBuffer need, ffi::AnyBuffer rows,
    ffi::AnyBuffer profile, ffi::AnyBuffer radius, ffi::AnyBuffer mass,
    ffi::AnyBuffer inertia, ffi::AnyBuffer wall_x0, ffi::AnyBuffer pair_i,
    ffi::AnyBuffer pair_j, ffi::AnyBuffer pair_slot, ffi::AnyBuffer meff,
    ffi::AnyBuffer reference, ffi::AnyBuffer vw, ffi::Result<ffi::AnyBuffer> o_pos,
    ffi::Result<ffi::AnyBuffer> o_vel, ffi::Result<ffi::AnyBuffer> o_omega,
    ffi::Result<ffi::AnyBuffer> o_force, ffi::Result<ffi::AnyBuffer> o_torque,
    ffi::Result<ffi::AnyBuffer> o_wall_offset, ffi::Result<ffi::AnyBuffer> o_top_z,
    ffi::Result<ffi::AnyBuffer> o_top_vz, ffi::Result<ffi::AnyBuffer> o_time,
    ffi::Result<ffi::AnyBuffer> o_wall_force, ffi::Result<ffi::AnyBuffer> o_xi,
    ffi::Result<ffi::AnyBuffer> o_status, ffi::Result<ffi::AnyBuffer> o_t,
    ffi::Result<ffi::AnyBuffer> o_need, ffi::Result<ffi::AnyBuffer> o_rows,
    ffi::Result<ffi::AnyBuffer> o_profile) {
  const auto dtype = pos.element_type();
  // The outputs alias these inputs, in this order (Updated; jshear.dem.compiled_steps).
  ffi::Result<ffi::AnyBuffer> outs[kUpdated] = {o_pos,    o_vel,        o_omega,  o_force,
                                        o_torque, o_wall_offset, o_top_z, o_top_vz,
                                        o_time,   o_wall_force, o_xi,     o_status,
                                        o_t,      o_need,       o_rows,   o_profile};
  Buffers in{pos,      vel,    omega,      force,      torque, radius,  mass,
             inertia,  wall_x0, wall_offset, top_z,    top_vz, time,    wall_force,
             xi,       status, pair_i,     pair_j,     pair_slot, meff, reference,
             vw,       t,      need,       rows,       profile};
  auto scene = [&](auto zero) {
    using T = decltype(zero);
    Scene<T> sc;
    sc.law = law_of<T>(law);
    sc.n_wall = law.n_wall; sc.W = law.width; sc.n_steps = n_steps; sc.n_bins = n_bins;
    sc.pressure = T(pressure); sc.wall_mass = T(wall_mass); sc.z_bottom = T(z_bottom);
    sc.wall_radius = T(wall_radius);
    const T half_skin = T(skin) / T(2);
    sc.half_skin_sq = half_skin * half_skin;
    sc.skin = T(skin);
    sc.drag = T(drag); sc.moves_top = moves_top; sc.with_profile = with_profile;
    sc.margin = T(margin);
    sc.bit_non_finite = int32_t(bit_non_finite); sc.bit_escaped = int32_t(bit_escaped);
    sc.bit_excess = int32_t(bit_excess);
    return sc;
  };
  if (dtype == ffi::DataType::F64) return run<double>(scene(0.0), in, outs, dtype);
  if (dtype == ffi::DataType::F32) return run<float>(scene(0.0f), in, outs, dtype);
  return ffi::Error::InvalidArgument(std::string("dem_steps: pos is ") + type_name(dtype) +
                                     ", expected float32 or float64");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JshearDemSteps, dem_steps_impl,
    ffi::Ffi::Bind()
        .Attr<LawAttrs>("law")
        .Attr<int64_t>("n_steps")
        .Attr<int64_t>("n_bins")
        .Attr<bool>("with_profile")
        .Attr<double>("pressure")
        .Attr<double>("wall_mass")
        .Attr<double>("z_bottom")
        .Attr<double>("wall_radius")
        .Attr<double>("skin")
        .Attr<double>("drag")
        .Attr<bool>("moves_top")
        .Attr<double>("margin")
        .Attr<int64_t>("bit_non_finite")
        .Attr<int64_t>("bit_escaped")
        .Attr<int64_t>("bit_excess")
        .Arg<ffi::AnyBuffer>()   // pos (aliased by the 1st output)
        .Arg<ffi::AnyBuffer>()   // vel
        .Arg<ffi::AnyBuffer>()   // omega
        .Arg<ffi::AnyBuffer>()   // force
        .Arg<ffi::AnyBuffer>()   // torque
        .Arg<ffi::AnyBuffer>()   // wall_offset
        .Arg<ffi::AnyBuffer>()   // top_z
        .Arg<ffi::AnyBuffer>()   // top_vz
        .Arg<ffi::AnyBuffer>()   // time
        .Arg<ffi::AnyBuffer>()   // wall_force
        .Arg<ffi::AnyBuffer>()   // xi
        .Arg<ffi::AnyBuffer>()   // status
        .Arg<ffi::AnyBuffer>()   // t
        .Arg<ffi::AnyBuffer>()   // need
        .Arg<ffi::AnyBuffer>()   // rows
        .Arg<ffi::AnyBuffer>()   // profile (aliased by the 16th output)
        .Arg<ffi::AnyBuffer>()   // radius
        .Arg<ffi::AnyBuffer>()   // mass
        .Arg<ffi::AnyBuffer>()   // inertia
        .Arg<ffi::AnyBuffer>()   // wall_x0
        .Arg<ffi::AnyBuffer>()   // pair_i
        .Arg<ffi::AnyBuffer>()   // pair_j
        .Arg<ffi::AnyBuffer>()   // pair_slot
        .Arg<ffi::AnyBuffer>()   // pair_meff
        .Arg<ffi::AnyBuffer>()   // reference
        .Arg<ffi::AnyBuffer>()   // vw
        .Ret<ffi::AnyBuffer>()   // pos
        .Ret<ffi::AnyBuffer>()   // vel
        .Ret<ffi::AnyBuffer>()   // omega
        .Ret<ffi::AnyBuffer>()   // force
        .Ret<ffi::AnyBuffer>()   // torque
        .Ret<ffi::AnyBuffer>()   // wall_offset
        .Ret<ffi::AnyBuffer>()   // top_z
        .Ret<ffi::AnyBuffer>()   // top_vz
        .Ret<ffi::AnyBuffer>()   // time
        .Ret<ffi::AnyBuffer>()   // wall_force
        .Ret<ffi::AnyBuffer>()   // xi
        .Ret<ffi::AnyBuffer>()   // status
        .Ret<ffi::AnyBuffer>()   // t
        .Ret<ffi::AnyBuffer>()   // need
        .Ret<ffi::AnyBuffer>()   // rows
        .Ret<ffi::AnyBuffer>());  // profile
