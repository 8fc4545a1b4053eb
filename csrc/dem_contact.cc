// The DEM contact step of jshear (LAMMPS gran/hooke/history) as an XLA FFI handler for
// the CPU, one member after another (a vmapped batch arrives whole, "broadcast_all"):
//   1. which listed pairs touch (vectorised), and the touching pairs' inputs compacted,
//      block by block of the list (in a dense packing ~1 listed pair in 3 touches: the
//      law, bound by its divisions and square roots, runs on those only);
//   2. the touching pairs' row order (a counting sort by their lower index);
//   3. the contact law once per touching pair (vectorised, multiversioned), the new
//      history by pair (the others exactly 0);
//   4. forces and torques by the half list of the touching pairs in row order (each pair
//      once, the reaction to its higher index): every grain sums its contributions in
//      ascending partner order, the order of jshear.dem.step.row_sum over its sorted
//      row, so that a trajectory does not depend on when the list was rebuilt; and the
//      walls' reaction, per grain in slot order, then over the grains in index order.
//
// The law mirrors jshear.contact.pair_force operation for operation (same expressions,
// same association), so that float64 results agree with XLA's to the last bit where
// neither compiler contracts a multiply and an add into an FMA (this code never does:
// -ffp-contract=off), and to ~1e-13 relative where XLA does. Built with -DJSHEAR_PROFILE
// it prints the time of each part per call to stderr at exit.
//
// Buffers (a leading batch of M members on every one, from vmap's "broadcast_all"; a
// batch of 1 on an input is read by every member):
//   x, z, vx, vz, radius  [M, n_total]   partner tables, bulk grains then walls
//   omega                 [M, n_total]   ([M, 0] without friction)
//   pair_i, pair_j        [M, P] int32   each pair's grains i < j
//   pair_meff             [M, P]
//   pair_slot             [M, P] int32   valid where < W n
//   xi                    [M, 2, P]      history ([M, 0, P] without friction)
// The attribute "law" (LawAttrs: dem_contact_core.h) gives the law, n_wall, friction and
// width W (the rows' slots); n is the
// results', P pair_i's. Every buffer's type and shape is checked first
// (csrc/ffi_batch.h): a mismatch is an invalid-argument error naming it.
// Results:
//   force [M, n, 2], torque [M, n] ([M, 0]), xi [M, 2, P] ([M, 0, P]),
//   wall_force [M, 2, 2], excess [M] bool.
//
// Besides the handler the object exports what it was built against (JshearFfiApiMajor,
// JshearFfiApiMinor, JshearBuiltWithJaxlib, end of file), which jshear.dem.kernel reads
// before it registers the handler with the runtime's XLA.

#include <cstdint>

#include "dem_contact_core.h"

namespace {

template <typename T>
ffi::Error run(const Law<T>& law, int64_t n_wall, int64_t W, ffi::AnyBuffer x,
               ffi::AnyBuffer z, ffi::AnyBuffer vx, ffi::AnyBuffer vz, ffi::AnyBuffer radius,
               ffi::AnyBuffer omega, ffi::AnyBuffer pair_i, ffi::AnyBuffer pair_j,
               ffi::AnyBuffer pair_meff, ffi::AnyBuffer pair_slot, ffi::AnyBuffer xi,
               ffi::AnyBuffer force, ffi::AnyBuffer torque, ffi::AnyBuffer xi_out,
               ffi::AnyBuffer wall, ffi::AnyBuffer excess) {
  constexpr const char* who = "dem_contact";
  const auto F = x.element_type(), I = ffi::DataType::S32;
  // The batch and n from force [M, n, 2] (a result: its shape is the caller's), P from
  // pair_i; the rest from the attributes.
  const Batch batch = batch_of(force, 2);
  const int64_t M = batch.members;
  const int64_t n = dim_from_end(force, 1), P = dim_from_end(pair_i, 0);
  const int64_t n_total = n + 2 * n_wall;
  const int64_t n_rot = law.friction ? n : 0, n_xi = law.friction ? 2 : 0;
  if (W < 0 || n_wall < 0)
    return ffi::Error::InvalidArgument("dem_contact: width and n_wall must be >= 0");
  JSHEAR_CHECK(check_buffer(who, "force", force, F, batch, {n, 2}));
  JSHEAR_CHECK(check_buffer(who, "pair_i", pair_i, I, batch, {P}, true));
  struct In {
    const char* name;
    const ffi::AnyBuffer* b;
    ffi::DataType type;
    Dims member;
    int64_t stride;
  };
  enum { kX, kZ, kVx, kVz, kRadius, kOmega, kPairI, kPairJ, kMeff, kPairSlot, kXi };
  In ins[] = {{"x", &x, F, {n_total}, 0},           {"z", &z, F, {n_total}, 0},
              {"vx", &vx, F, {n_total}, 0},         {"vz", &vz, F, {n_total}, 0},
              {"radius", &radius, F, {n_total}, 0},
              {"omega", &omega, F, {law.friction ? n_total : 0}, 0},
              {"pair_i", &pair_i, I, {P}, 0},       {"pair_j", &pair_j, I, {P}, 0},
              {"pair_meff", &pair_meff, F, {P}, 0}, {"pair_slot", &pair_slot, I, {P}, 0},
              {"xi", &xi, F, {n_xi, P}, 0}};
  for (auto& in : ins)
    JSHEAR_CHECK(check_buffer(who, in.name, *in.b, in.type, batch, in.member, true, &in.stride));
  JSHEAR_CHECK(check_buffer(who, "torque", torque, F, batch, {n_rot}));
  JSHEAR_CHECK(check_buffer(who, "xi (result)", xi_out, F, batch, {n_xi, P}));
  JSHEAR_CHECK(check_buffer(who, "wall_force", wall, F, batch, {2, 2}));
  JSHEAR_CHECK(check_buffer(who, "excess", excess, ffi::DataType::PRED, batch, {}));
  thread_local Scratch<T> scratch;  // reused across calls
  for (int64_t k = 0; k < M; ++k) {
    Member<T> m;
    auto f = [&](int idx) { return ins[idx].b->template reinterpret_data<T>() + k * ins[idx].stride; };
    auto g = [&](int idx) {
      return ins[idx].b->template reinterpret_data<int32_t>() + k * ins[idx].stride;
    };
    m.x = f(kX); m.z = f(kZ); m.vx = f(kVx); m.vz = f(kVz); m.radius = f(kRadius);
    m.omega = f(kOmega); m.pair_i = g(kPairI); m.pair_j = g(kPairJ); m.meff = f(kMeff);
    m.pair_slot = g(kPairSlot); m.xi = f(kXi);
    m.force = force.reinterpret_data<T>() + k * 2 * n;
    m.torque = law.friction ? torque.reinterpret_data<T>() + k * n : nullptr;
    m.xi_out = law.friction ? xi_out.reinterpret_data<T>() + k * 2 * P : nullptr;
    m.wall = wall.reinterpret_data<T>() + k * 4;
    m.excess = excess.reinterpret_data<bool>() + k;
    member_step<T>(law, n, n_wall, n_total, P, W, m, scratch);
  }
  return ffi::Error::Success();
}

ffi::Error dem_contact_impl(const LawAttrs& attrs, ffi::AnyBuffer x, ffi::AnyBuffer z,
                            ffi::AnyBuffer vx, ffi::AnyBuffer vz, ffi::AnyBuffer radius,
                            ffi::AnyBuffer omega, ffi::AnyBuffer pair_i,
                            ffi::AnyBuffer pair_j, ffi::AnyBuffer pair_meff,
                            ffi::AnyBuffer pair_slot, ffi::AnyBuffer xi,
                            ffi::Result<ffi::AnyBuffer> force,
                            ffi::Result<ffi::AnyBuffer> torque,
                            ffi::Result<ffi::AnyBuffer> xi_out,
                            ffi::Result<ffi::AnyBuffer> wall,
                            ffi::Result<ffi::AnyBuffer> excess) {
  const auto dtype = x.element_type();
  const int64_t n_wall = attrs.n_wall, W = attrs.width;
  if (dtype == ffi::DataType::F64)
    return run<double>(law_of<double>(attrs), n_wall, W, x, z, vx, vz, radius, omega, pair_i,
                       pair_j, pair_meff, pair_slot, xi, *force, *torque, *xi_out, *wall,
                       *excess);
  if (dtype == ffi::DataType::F32)
    return run<float>(law_of<float>(attrs), n_wall, W, x, z, vx, vz, radius, omega, pair_i,
                      pair_j, pair_meff, pair_slot, xi, *force, *torque, *xi_out, *wall,
                      *excess);
  return ffi::Error::InvalidArgument(std::string("dem_contact: x is ") + type_name(dtype) +
                                     ", expected float32 or float64");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JshearDemContact, dem_contact_impl,
    ffi::Ffi::Bind()
        .Attr<LawAttrs>("law")
        .Arg<ffi::AnyBuffer>()  // x
        .Arg<ffi::AnyBuffer>()  // z
        .Arg<ffi::AnyBuffer>()  // vx
        .Arg<ffi::AnyBuffer>()  // vz
        .Arg<ffi::AnyBuffer>()  // radius
        .Arg<ffi::AnyBuffer>()  // omega
        .Arg<ffi::AnyBuffer>()  // pair_i
        .Arg<ffi::AnyBuffer>()  // pair_j
        .Arg<ffi::AnyBuffer>()  // pair_meff
        .Arg<ffi::AnyBuffer>()  // pair_slot
        .Arg<ffi::AnyBuffer>()  // xi
        .Ret<ffi::AnyBuffer>()  // force
        .Ret<ffi::AnyBuffer>()  // torque
        .Ret<ffi::AnyBuffer>()  // xi
        .Ret<ffi::AnyBuffer>()  // wall_force
        .Ret<ffi::AnyBuffer>());  // excess

// What this object was built against, read by jshear.dem.kernel before it registers the
// handler, so that a runtime whose XLA can't serve it is never handed it: the XLA FFI API
// version of the headers compiled in (XLA registers a handler of FFI API 0.1 up to its own
// version: xla/ffi/ffi_api.cc; which jaxlib ships which version: docs/getting-started.md),
// and the jaxlib those headers came from (setup.py defines it; "unknown" in a build
// by hand).
#ifndef JSHEAR_JAXLIB_VERSION
#define JSHEAR_JAXLIB_VERSION "unknown"
#endif
// The hash of csrc/'s sources this object was built from (setup.py: jshear._sources);
// "unknown" in a build by hand.
#ifndef JSHEAR_SOURCE_HASH
#define JSHEAR_SOURCE_HASH "unknown"
#endif

extern "C" {
__attribute__((visibility("default"))) int JshearFfiApiMajor() { return XLA_FFI_API_MAJOR; }
__attribute__((visibility("default"))) int JshearFfiApiMinor() { return XLA_FFI_API_MINOR; }
__attribute__((visibility("default"))) const char* JshearBuiltWithJaxlib() {
  return JSHEAR_JAXLIB_VERSION;
}
__attribute__((visibility("default"))) const char* JshearSourceHash() {
  return JSHEAR_SOURCE_HASH;
}
}
