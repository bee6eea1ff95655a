// A block of L = kLanes<T> consecutive rows of N entries, turned into its tile: N lane vectors,
// the j-th holding entry j of every row of the block (tile[j][l] = row l, entry j), and back.
//
// Rows of N >= L entries are read as L-entry chunks (one vector) starting at 0, L, 2L, ... and,
// for the last, at N - L (overlapping the one before when L does not divide N): every chunk
// lies inside its row, so no load or store crosses into a neighbour row (which another thread
// may be writing) or past the tensor; the overlap is written twice with the same values.  A
// chunk of L rows is transposed in registers (transpose).  Shorter rows are copied entry by
// entry.  A block of fewer than L rows (the last one) goes through a staging buffer, the
// missing rows as zeros.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "lanes.h"

namespace chain {

// The two halves of one level of the transpose on rows a and b = the row B below it: Low keeps
// a's lanes with bit B clear and takes b's lanes with bit B clear into the lanes with it set,
// High takes a's lanes with bit B set into the lanes with it clear and keeps b's.
template <int L, int B>
struct Low {
  static constexpr int at(int c) { return (c & B) ? L + c - B : c; }
};
template <int L, int B>
struct High {
  static constexpr int at(int c) { return (c & B) ? L + c : c + B; }
};

// v[k][l] <- v[l][k] for the L x L matrix held in v[0..L): the off-diagonal blocks of each size
// swapped in turn (L/2, ..., 2, 1), L log2(L) shuffles in all.
template <typename T, int B = kLanes<T> / 2>
inline void transpose(Vec<T>* v) {
  constexpr int L = kLanes<T>;
  for (int i = 0; i < L; ++i) {
    if (i & B) continue;
    const Vec<T> a = v[i], b = v[i + B];
    v[i] = shuffle<T, Low<L, B>>(a, b);
    v[i + B] = shuffle<T, High<L, B>>(a, b);
  }
  if constexpr (B > 1) transpose<T, B / 2>(v);
}

// Where the c-th chunk (kLanes<T> entries) of a row of n >= kLanes<T> entries starts.
template <typename T>
inline int64_t chunk_start(int64_t c, int64_t n) {
  return std::min<int64_t>(kLanes<T> * c, n - kLanes<T>);
}
template <typename T>
inline int64_t chunk_count(int64_t n) {
  return (n + kLanes<T> - 1) / kLanes<T>;
}

// tile[0..n) <- the L rows of n entries at src (rows of them present, the others zero);
// staging holds L * n entries (used only when rows < L).
template <typename T>
inline void load_tile(const T* src, int64_t n, int rows, Vec<T>* tile, T* staging) {
  constexpr int L = kLanes<T>;
  if (rows < L) {
    std::memset(staging, 0, sizeof(T) * L * n);
    std::memcpy(staging, src, sizeof(T) * rows * n);
    src = staging;
  }
  if (n < L) {
    for (int64_t j = 0; j < n; ++j)
      for (int l = 0; l < L; ++l) tile[j][l] = src[l * n + j];
    return;
  }
  for (int64_t c = 0; c < chunk_count<T>(n); ++c) {
    const int64_t at = chunk_start<T>(c, n);
    Vec<T> v[L];
    for (int l = 0; l < L; ++l) v[l] = load(src + l * n + at);
    transpose<T>(v);
    for (int k = 0; k < L; ++k) tile[at + k] = v[k];
  }
}

// The first `rows` rows of n entries at dst <- out(tile[0..n)), out applied to each vector
// (a last lane-wise step of the caller's, taken here rather than in a pass of its own).
template <typename T, typename Out>
inline void store_tile(const Vec<T>* tile, int64_t n, int rows, T* dst, const Out& out) {
  constexpr int L = kLanes<T>;
  if (n < L) {
    for (int64_t j = 0; j < n; ++j) {
      const Vec<T> v = out(tile[j]);
      for (int l = 0; l < rows; ++l) dst[l * n + j] = v[l];
    }
    return;
  }
  for (int64_t c = 0; c < chunk_count<T>(n); ++c) {
    const int64_t at = chunk_start<T>(c, n);
    Vec<T> v[L];
    for (int k = 0; k < L; ++k) v[k] = out(tile[at + k]);
    transpose<T>(v);
    for (int l = 0; l < rows; ++l) store(dst + l * n + at, v[l]);
  }
}

template <typename T>
inline void store_tile(const Vec<T>* tile, int64_t n, int rows, T* dst) {
  store_tile(tile, n, rows, dst, [](Vec<T> v) { return v; });
}

}  // namespace chain
