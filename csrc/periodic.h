// The periodic box's two operations, shared by csrc/'s handlers (one copy of each): the
// floored mod of jnp.mod and the minimum image of jshear.dem.geometry.
#pragma once

#include <cmath>

#include "round_even.h"

namespace {

// jnp.mod(a, b) of floats: C's fmod (exact), moved to the sign of b as XLA's floored mod.
template <typename T>
inline T floored_mod(T a, T b) {
  const T r = std::fmod(a, b);
  return (r != T(0) && ((r < T(0)) != (b < T(0)))) ? r + b : r;
}

// d - side * round_half_even(d / side), the minimum image of jshear.dem.geometry.
template <typename T>
inline T min_image(T d, T side) {
  return d - side * round_even(d / side);
}

}  // namespace
