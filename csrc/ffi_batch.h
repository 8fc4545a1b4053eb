// Shapes of the buffers an XLA FFI handler of jshear's gets under `jax.vmap`'s
// "broadcast_all" (a leading batch of members on every buffer), shared by csrc/'s
// handlers.
#pragma once

#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace {

// Leading batch of a buffer whose trailing `rank` dims are one member's.
inline int64_t batch_of(const xla::ffi::AnyBuffer& b, size_t rank) {
  auto d = b.dimensions();
  int64_t m = 1;
  for (size_t k = 0; k + rank < d.size(); ++k) m *= d[k];
  return m;
}

// Elements of one member's part of a buffer (its trailing `rank` dims).
inline int64_t member_size(const xla::ffi::AnyBuffer& b, size_t rank) {
  auto d = b.dimensions();
  int64_t s = 1;
  for (size_t k = d.size() - rank; k < d.size(); ++k) s *= d[k];
  return s;
}

}  // namespace
