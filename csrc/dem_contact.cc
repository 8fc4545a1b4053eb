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
//   partner, slot_pair    [M, W, n] int32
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
ffi::Error run(const Law<T>& law, int64_t n_wall, ffi::AnyBuffer x, ffi::AnyBuffer z,
               ffi::AnyBuffer vx, ffi::AnyBuffer vz, ffi::AnyBuffer radius,
               ffi::AnyBuffer omega, ffi::AnyBuffer pair_i, ffi::AnyBuffer pair_j,
               ffi::AnyBuffer pair_meff, ffi::AnyBuffer pair_slot, ffi::AnyBuffer xi,
               ffi::AnyBuffer partner, ffi::AnyBuffer slot_pair, ffi::AnyBuffer force,
               ffi::AnyBuffer torque, ffi::AnyBuffer xi_out, ffi::AnyBuffer wall,
               ffi::AnyBuffer excess) {
  auto xd = x.dimensions();
  auto pd = partner.dimensions();
  auto qd = pair_i.dimensions();
  if (xd.size() < 1 || pd.size() < 2 || qd.size() < 1)
    return ffi::Error::InvalidArgument("dem_contact: bad ranks");
  const int64_t n_total = xd.back();
  const int64_t W = pd[pd.size() - 2], n = pd.back();
  const int64_t P = qd.back();
  if (n + 2 * n_wall != n_total)
    return ffi::Error::InvalidArgument("dem_contact: n_total != n + 2 n_wall");
  const int64_t M = batch_of(force, 2);
  struct In {
    const ffi::AnyBuffer* b;
    size_t rank;
    int64_t stride;
  };
  In ins[] = {{&x, 1, 0},      {&z, 1, 0},         {&vx, 1, 0},        {&vz, 1, 0},
              {&radius, 1, 0}, {&omega, 1, 0},     {&pair_i, 1, 0},    {&pair_j, 1, 0},
              {&pair_meff, 1, 0}, {&pair_slot, 1, 0}, {&xi, 2, 0},     {&partner, 2, 0},
              {&slot_pair, 2, 0}};
  for (auto& in : ins) {
    const int64_t b = batch_of(*in.b, in.rank);
    if (b != M && b != 1)
      return ffi::Error::InvalidArgument("dem_contact: inconsistent batch sizes");
    in.stride = b == 1 ? 0 : member_size(*in.b, in.rank);
  }
  if (law.friction && (member_size(omega, 1) != n_total || member_size(xi, 2) != 2 * P))
    return ffi::Error::InvalidArgument("dem_contact: friction needs omega and xi");
  thread_local Scratch<T> scratch;  // reused across calls
  for (int64_t k = 0; k < M; ++k) {
    Member<T> m;
    auto f = [&](int idx) { return ins[idx].b->template reinterpret_data<T>() + k * ins[idx].stride; };
    auto g = [&](int idx) {
      return ins[idx].b->template reinterpret_data<int32_t>() + k * ins[idx].stride;
    };
    m.x = f(0); m.z = f(1); m.vx = f(2); m.vz = f(3); m.radius = f(4); m.omega = f(5);
    m.pair_i = g(6); m.pair_j = g(7); m.meff = f(8); m.pair_slot = g(9); m.xi = f(10);
    m.partner = g(11); m.slot_pair = g(12);
    m.force = force.reinterpret_data<T>() + k * 2 * n;
    m.torque = law.friction ? torque.reinterpret_data<T>() + k * n : nullptr;
    m.xi_out = law.friction ? xi_out.reinterpret_data<T>() + k * 2 * P : nullptr;
    m.wall = wall.reinterpret_data<T>() + k * 4;
    m.excess = excess.reinterpret_data<bool>() + k;
    member_step<T>(law, n, n_wall, n_total, P, W, m, scratch);
  }
  return ffi::Error::Success();
}

ffi::Error dem_contact_impl(double kn, double kt, double gamma_n, double gamma_t, double mu,
                            bool limit_damping, double dt, double lx, double lz,
                            double max_overlap, int64_t n_wall, bool friction,
                            ffi::AnyBuffer x, ffi::AnyBuffer z, ffi::AnyBuffer vx,
                            ffi::AnyBuffer vz, ffi::AnyBuffer radius, ffi::AnyBuffer omega,
                            ffi::AnyBuffer pair_i, ffi::AnyBuffer pair_j,
                            ffi::AnyBuffer pair_meff, ffi::AnyBuffer pair_slot,
                            ffi::AnyBuffer xi, ffi::AnyBuffer partner,
                            ffi::AnyBuffer slot_pair, ffi::Result<ffi::AnyBuffer> force,
                            ffi::Result<ffi::AnyBuffer> torque,
                            ffi::Result<ffi::AnyBuffer> xi_out,
                            ffi::Result<ffi::AnyBuffer> wall,
                            ffi::Result<ffi::AnyBuffer> excess) {
  for (auto* b : {&pair_i, &pair_j, &pair_slot, &partner, &slot_pair})
    if (b->element_type() != ffi::DataType::S32)
      return ffi::Error::InvalidArgument("dem_contact: index arrays must be int32");
  const auto dtype = x.element_type();
  for (auto* b : {&z, &vx, &vz, &radius, &omega, &pair_meff, &xi})
    if (b->element_type() != dtype)
      return ffi::Error::InvalidArgument("dem_contact: mixed float dtypes");
  if (excess->element_type() != ffi::DataType::PRED)
    return ffi::Error::InvalidArgument("dem_contact: excess must be bool");
  if (dtype == ffi::DataType::F64) {
    Law<double> law{kn, kt, gamma_n, gamma_t, mu, dt, lx, lz, max_overlap, limit_damping,
                    friction};
    return run<double>(law, n_wall, x, z, vx, vz, radius, omega, pair_i, pair_j, pair_meff,
                       pair_slot, xi, partner, slot_pair, *force, *torque, *xi_out, *wall,
                       *excess);
  }
  if (dtype == ffi::DataType::F32) {
    // The JAX law's Python constants are weakly typed: they act in the arrays' dtype.
    Law<float> law{float(kn), float(kt), float(gamma_n), float(gamma_t), float(mu),
                   float(dt), float(lx), float(lz), float(max_overlap), limit_damping,
                   friction};
    return run<float>(law, n_wall, x, z, vx, vz, radius, omega, pair_i, pair_j, pair_meff,
                      pair_slot, xi, partner, slot_pair, *force, *torque, *xi_out, *wall,
                      *excess);
  }
  return ffi::Error::InvalidArgument("dem_contact: float32 or float64 only");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JshearDemContact, dem_contact_impl,
    ffi::Ffi::Bind()
        .Attr<double>("kn")
        .Attr<double>("kt")
        .Attr<double>("gamma_n")
        .Attr<double>("gamma_t")
        .Attr<double>("mu")
        .Attr<bool>("limit_damping")
        .Attr<double>("dt")
        .Attr<double>("lx")
        .Attr<double>("lz")
        .Attr<double>("max_overlap")
        .Attr<int64_t>("n_wall")
        .Attr<bool>("friction")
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
        .Arg<ffi::AnyBuffer>()  // partner
        .Arg<ffi::AnyBuffer>()  // slot_pair
        .Ret<ffi::AnyBuffer>()  // force
        .Ret<ffi::AnyBuffer>()  // torque
        .Ret<ffi::AnyBuffer>()  // xi
        .Ret<ffi::AnyBuffer>()  // wall_force
        .Ret<ffi::AnyBuffer>());  // excess

// What this object was built against, read by jshear.dem.kernel before it registers the
// handler, so that a runtime whose XLA can't serve it is never handed it: the XLA FFI API
// version of the headers compiled in (XLA registers a handler of FFI API 0.1 up to its own
// version: xla/ffi/ffi_api.cc; jaxlib 0.6.1-0.8.0 ship 0.1, 0.8.1-0.9.0 0.2, 0.9.1-0.10.2
// 0.3), and the jaxlib those headers came from (setup.py defines it; "unknown" in a build
// by hand).
#ifndef JSHEAR_JAXLIB_VERSION
#define JSHEAR_JAXLIB_VERSION "unknown"
#endif

extern "C" {
__attribute__((visibility("default"))) int JshearFfiApiMajor() { return XLA_FFI_API_MAJOR; }
__attribute__((visibility("default"))) int JshearFfiApiMinor() { return XLA_FFI_API_MINOR; }
__attribute__((visibility("default"))) const char* JshearBuiltWithJaxlib() {
  return JSHEAR_JAXLIB_VERSION;
}
}
