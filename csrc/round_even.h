// Round half to even, branch-free (as jnp.round and std::nearbyint in the default
// rounding mode), shared by csrc/'s handlers: baseline x86-64 has no rounding instruction
// (nearbyint is a library call there), and a branch would keep the loops from
// vectorising. For |y| < 2^m (m mantissa bits) y + copysign(2^m, y) has a unit ulp, so
// the addition rounds y to an integer, half to even, and the subtraction is exact;
// larger |y| are integers already (or inf, NaN). copysign keeps nearbyint's sign of a
// zero result. Exact unless built with -ffast-math (which would fold the two
// operations: never build this with it).
#pragma once

#include <cmath>

namespace {

template <typename T>
struct RoundConst;
template <>
struct RoundConst<double> {
  static constexpr double two_m = 4503599627370496.0;  // 2^52
};
template <>
struct RoundConst<float> {
  static constexpr float two_m = 8388608.0f;  // 2^23
};

template <typename T>
inline T round_even(T y) {
  const T c = std::copysign(RoundConst<T>::two_m, y);
  const T t = std::copysign((y + c) - c, y);
  return std::fabs(y) < RoundConst<T>::two_m ? t : y;
}

}  // namespace
