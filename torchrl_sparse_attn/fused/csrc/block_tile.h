// A block of kLanes consecutive rows of N entries, turned into its tile: N lane vectors, the
// j-th holding entry j of every row of the block (tile[j][l] = row l, entry j), and back.
//
// Rows of N >= 16 entries are read as 16-entry chunks starting at 0, 16, 32, ... and, for the
// last, at N - 16 (overlapping the one before when 16 does not divide N): every chunk lies
// inside its row, so no load or store crosses into a neighbour row (which another thread may
// be writing) or past the tensor; the overlap is written twice with the same values.  A chunk
// of kLanes rows is transposed in registers (transpose16).  Shorter rows are copied entry by
// entry.  A block of fewer than kLanes rows (the last one) goes through a staging buffer, the
// missing rows as zeros.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "lanes.h"

namespace chain {

// One butterfly level of the transpose: rows i and i + B (bit B of i clear) swap the lanes
// with bit B set of row i against the lanes with bit B clear of row i + B.
template <typename T, int B>
inline void butterfly(Vec<T>* v) {
  static_assert(kLanes == 16, "the shuffles below are written for 16 lanes");
#define CHAIN_LOW(c) (((c) & B) ? kLanes + (c) - B : (c))
#define CHAIN_HIGH(c) (((c) & B) ? kLanes + (c) : (c) + B)
  for (int i = 0; i < kLanes; ++i) {
    if (i & B) continue;
    const Vec<T> a = v[i], b = v[i + B];
    v[i] = CHAIN_SHUFFLE16(T, a, b, CHAIN_LOW);
    v[i + B] = CHAIN_SHUFFLE16(T, a, b, CHAIN_HIGH);
  }
#undef CHAIN_LOW
#undef CHAIN_HIGH
}

// v[k][l] <- v[l][k] for the kLanes x kLanes matrix held in v[0..kLanes): the off-diagonal
// blocks of each size swapped in turn (8, 4, 2, 1), 64 shuffles in all.
template <typename T>
inline void transpose16(Vec<T>* v) {
  butterfly<T, 8>(v);
  butterfly<T, 4>(v);
  butterfly<T, 2>(v);
  butterfly<T, 1>(v);
}

// Where the c-th 16-entry chunk of a row of n >= 16 entries starts.
inline int64_t chunk_start(int64_t c, int64_t n) { return std::min<int64_t>(16 * c, n - 16); }
inline int64_t chunk_count(int64_t n) { return (n + 15) / 16; }

// tile[0..n) <- the kLanes rows of n entries at src (rows of them present, the others zero);
// staging holds kLanes * n entries (used only when rows < kLanes).
template <typename T>
inline void load_tile(const T* src, int64_t n, int rows, Vec<T>* tile, T* staging) {
  if (rows < kLanes) {
    std::memset(staging, 0, sizeof(T) * kLanes * n);
    std::memcpy(staging, src, sizeof(T) * rows * n);
    src = staging;
  }
  if (n < 16) {
    for (int64_t j = 0; j < n; ++j)
      for (int l = 0; l < kLanes; ++l) tile[j][l] = src[l * n + j];
    return;
  }
  for (int64_t c = 0; c < chunk_count(n); ++c) {
    const int64_t at = chunk_start(c, n);
    Vec<T> v[kLanes];
    for (int l = 0; l < kLanes; ++l) v[l] = load(src + l * n + at);
    transpose16<T>(v);
    for (int k = 0; k < kLanes; ++k) tile[at + k] = v[k];
  }
}

// The first `rows` rows of n entries at dst <- out(tile[0..n)), out applied to each vector
// (a last lane-wise step of the caller's, taken here rather than in a pass of its own).
template <typename T, typename Out>
inline void store_tile(const Vec<T>* tile, int64_t n, int rows, T* dst, const Out& out) {
  if (n < 16) {
    for (int64_t j = 0; j < n; ++j) {
      const Vec<T> v = out(tile[j]);
      for (int l = 0; l < rows; ++l) dst[l * n + j] = v[l];
    }
    return;
  }
  for (int64_t c = 0; c < chunk_count(n); ++c) {
    const int64_t at = chunk_start(c, n);
    Vec<T> v[kLanes];
    for (int k = 0; k < kLanes; ++k) v[k] = out(tile[at + k]);
    transpose16<T>(v);
    for (int l = 0; l < rows; ++l) store(dst + l * n + at, v[l]);
  }
}

template <typename T>
inline void store_tile(const Vec<T>* tile, int64_t n, int rows, T* dst) {
  store_tile(tile, n, rows, dst, [](Vec<T> v) { return v; });
}

}  // namespace chain
