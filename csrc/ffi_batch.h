// The buffers an XLA FFI handler of jshear's gets under `jax.vmap`'s "broadcast_all" (a
// leading batch of members on every buffer), and the one check of each buffer's type and
// shape that csrc/'s handlers make before they read or write any: a buffer that is not
// what the handler was told (by its attributes and its other buffers) is an
// invalid-argument error naming the handler, the buffer and both shapes, never a crash
// or an overrun.
#pragma once

#include <cstdint>
#include <initializer_list>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace {

// The leading batch dims of a call's buffers, and their product (the members).
struct Batch {
  std::vector<int64_t> dims;
  int64_t members = 1;
};

// The batch of a call: the dims of `ref` before its trailing `rank` (one member's). Where
// `ref` has fewer dims, none: its own check then names it.
inline Batch batch_of(const xla::ffi::AnyBuffer& ref, size_t rank) {
  auto d = ref.dimensions();
  Batch b;
  for (size_t k = 0; k + rank < d.size(); ++k) {
    b.dims.push_back(d[k]);
    b.members *= d[k];
  }
  return b;
}

// Dim k from the end of a buffer's (k = 0: the last); -1 where it has fewer (a size taken
// from a buffer of too low a rank: that buffer's check names it).
inline int64_t dim_from_end(const xla::ffi::AnyBuffer& b, size_t k) {
  auto d = b.dimensions();
  return d.size() > k ? d[d.size() - 1 - k] : -1;
}

// One member's dims of a buffer (at most 4), as a braced list: {n, 2}.
struct Dims {
  int64_t d[4] = {0, 0, 0, 0};
  size_t rank = 0;
  Dims(std::initializer_list<int64_t> dims) {
    for (int64_t v : dims) d[rank++] = v;
  }
};

inline void append_dim(std::string& s, int64_t d) {
  if (s.size() > 1) s += ", ";
  s += d < 0 ? std::string("?") : std::to_string(d);  // ?: a size not known
}

inline const char* type_name(xla::ffi::DataType t) {
  switch (t) {
    case xla::ffi::DataType::F64: return "float64";
    case xla::ffi::DataType::F32: return "float32";
    case xla::ffi::DataType::S32: return "int32";
    case xla::ffi::DataType::U8: return "uint8";
    case xla::ffi::DataType::PRED: return "bool";
    default: return "another type";
  }
}

// Checks buffer `name` of handler `who`: element type `type` and shape `batch` then
// `member` (one member's dims). With `shared` (an input every member reads) a batch of
// 1s is accepted too. On success `*stride` is the elements from one member's part to the
// next (0 for a shared input). Nothing is allocated unless it fails.
inline xla::ffi::Error check_buffer(const char* who, const char* name,
                                    const xla::ffi::AnyBuffer& b, xla::ffi::DataType type,
                                    const Batch& batch, Dims member, bool shared = false,
                                    int64_t* stride = nullptr) {
  if (b.element_type() != type)
    return xla::ffi::Error::InvalidArgument(std::string(who) + ": " + name + " is " +
                                            type_name(b.element_type()) + ", expected " +
                                            type_name(type));
  auto d = b.dimensions();
  const size_t nb = batch.dims.size();
  auto want = [&](size_t k) { return k < nb ? batch.dims[k] : member.d[k - nb]; };
  bool same = d.size() == nb + member.rank, ones = shared && same;  // ones: batch of 1s
  for (size_t k = 0; k < d.size() && (same || ones); ++k) {
    same = same && d[k] == want(k);
    ones = ones && d[k] == (k < nb ? 1 : want(k));
  }
  if (!same && !ones) {
    std::string given = "[", expected = "[", one = "[";
    for (size_t k = 0; k < d.size(); ++k) append_dim(given, d[k]);
    for (size_t k = 0; k < nb + member.rank; ++k) {
      append_dim(expected, want(k));
      append_dim(one, k < nb ? 1 : want(k));
    }
    std::string msg = std::string(who) + ": " + name + " is " + given + "], expected " +
                      expected + "]";
    if (shared && nb) msg += " or " + one + "]";
    return xla::ffi::Error::InvalidArgument(msg);
  }
  if (stride) {
    int64_t s = 1;
    for (size_t k = 0; k < member.rank; ++k) s *= member.d[k];
    *stride = same && batch.members > 1 ? s : 0;
  }
  return xla::ffi::Error::Success();
}

// Returns from the calling handler where a check failed.
#define JSHEAR_CHECK(call)                          \
  do {                                              \
    xla::ffi::Error jshear_err_ = (call);           \
    if (!jshear_err_.success()) return jshear_err_;  \
  } while (0)

}  // namespace
