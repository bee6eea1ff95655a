// Lane vectors: one value per row of a block of kLanes<T> rows, so that the row kernels of
// block_forward.h and block_backward.h work on that many rows at once, each row in its own lane.
//
// They are GCC / Clang vector extensions, not intrinsics, one register of the widest vectors
// the build's target has (-march=native: AVX-512, AVX2, SSE2, NEON), so the same source builds
// on any machine that g++ or clang++ targets.  Not wider: comparisons (and the selects on
// them) of vectors wider than the target's are split lane by lane.  Every operation here is
// lane-wise but the shuffles (transposes and the folds over the lanes of one vector).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>

namespace chain {

// The bytes of the target's widest vector register.
#if defined(__AVX512F__)
constexpr int kVectorBytes = 64;
#elif defined(__AVX2__)  // AVX alone has no 256-bit integer operations for the masks
constexpr int kVectorBytes = 32;
#else
constexpr int kVectorBytes = 16;
#endif

// Rows per block: the lanes of one register of T (16 floats or 8 doubles with AVX-512).
template <typename T>
constexpr int kLanes = kVectorBytes / sizeof(T);

template <typename T>
struct LaneTypes;
template <>
struct LaneTypes<float> {
  typedef float vec __attribute__((vector_size(kVectorBytes)));
  typedef int32_t index;
  typedef index mask __attribute__((vector_size(kVectorBytes)));
  typedef int8_t bytes __attribute__((vector_size(kVectorBytes / 4)));
};
template <>
struct LaneTypes<double> {
  typedef double vec __attribute__((vector_size(kVectorBytes)));
  typedef int64_t index;
  typedef index mask __attribute__((vector_size(kVectorBytes)));
  typedef int8_t bytes __attribute__((vector_size(kVectorBytes / 8)));
};
// kLanes<T> values of T; a comparison of two gives a Mask (all ones where true, 0 where false).
template <typename T>
using Vec = typename LaneTypes<T>::vec;
template <typename T>
using Mask = typename LaneTypes<T>::mask;
// The integer of a Mask lane (as wide as T).
template <typename T>
using Index = typename LaneTypes<T>::index;
// kLanes<T> bytes (bools, as torch stores them).
template <typename T>
using Bytes = typename LaneTypes<T>::bytes;

template <typename T>
inline Vec<T> splat(T x) {
  return Vec<T>{} + x;  // a scalar operand is broadcast to every lane
}

// The lane-wise helpers below take any lane vector V (a Vec<T>, deduced) and the mask M of
// its comparisons.
template <typename V, typename M>
inline V select(M m, V a, V b) {
  return m ? a : b;
}

// a > 0 ? a : 0, and 0 for a NaN lane (the comparison is false there).
template <typename V>
inline V positive_part(V a) {
  return select(a > 0, a, V{});
}

template <typename V>
inline V lane_max(V a, V b) {
  return select(a > b, a, b);
}

// 1 where m is set, else 0, as T.
template <typename T>
inline Vec<T> ones_where(Mask<T> m) {
  return select(m, splat<T>(1), Vec<T>{});
}

// The lane indices 0, 1, ..., kLanes<T> - 1 as a Mask-typed (integer) vector.
template <typename T>
inline Mask<T> lane_index() {
  Mask<T> idx;
  for (int l = 0; l < kLanes<T>; ++l) idx[l] = l;
  return idx;
}

// out[c] = (a, b)[Pick::at(c)]: lane at(c) of a, or of b from kLanes<T> on, for a Pick whose
// constexpr at() gives the indices.  The two compilers spell constant shuffles differently.
template <typename Pick, typename V, typename M, std::size_t... C>
inline V shuffle_lanes(V a, V b, std::index_sequence<C...>) {
#if defined(__clang__)
  return __builtin_shufflevector(a, b, Pick::at(C)...);
#else
  return __builtin_shuffle(a, b, M{Pick::at(C)...});
#endif
}

template <typename T, typename Pick, typename V>
inline V shuffle(V a, V b) {
  return shuffle_lanes<Pick, V, Mask<T>>(a, b, std::make_index_sequence<kLanes<T>>{});
}

// Lane c takes lane c + K, wrapping around.
template <int L, int K>
struct Rotate {
  static constexpr int at(int c) { return (c + K) % L; }
};

// The lanes of v folded with op by halves (v op v rotated by L/2, then by L/4, ..., then 1):
// lane 0 holds the fold of all of them.
template <typename T, int K = kLanes<T> / 2, typename V, typename Op>
inline V fold_lanes(V v, const Op& op) {
  v = op(v, shuffle<T, Rotate<kLanes<T>, K>>(v, v));
  if constexpr (K > 1) v = fold_lanes<T, K / 2>(v, op);
  return v;
}

// The sum of the lanes of v.
template <typename T>
inline T lane_sum(Vec<T> v) {
  return fold_lanes<T>(v, [](Vec<T> a, Vec<T> b) { return a + b; })[0];
}

// Whether any lane of m is set.
template <typename T>
inline bool any(Mask<T> m) {
  return fold_lanes<T>(m, [](Mask<T> a, Mask<T> b) { return a | b; })[0] != 0;
}

// A set Mask lane is -1: subtracting masks counts lanes, as exact integers.
template <typename T>
inline Vec<T> as_values(Mask<T> counts) {
  return __builtin_convertvector(counts, Vec<T>);
}

template <typename T>
inline Vec<T> load(const T* p) {
  Vec<T> v;
  std::memcpy(&v, p, sizeof v);  // an unaligned vector load
  return v;
}

template <typename T>
inline void store(T* p, Vec<T> v) {
  std::memcpy(p, &v, sizeof v);
}

template <typename T>
inline Vec<T> lane_sqrt(Vec<T> a) {
  Vec<T> out;
  for (int l = 0; l < kLanes<T>; ++l) out[l] = std::sqrt(a[l]);  // vectorized: sqrtps / sqrtpd
  return out;
}

// exp(x) lane-wise for float: Cody-Waite range reduction and a degree-6 polynomial (Cephes'
// expf), ~1 ulp on [-87.3, 88.4]; anything below (-inf included) gives exactly 0.  The
// rounding of x / ln 2 is floor(x / ln 2 + 1/2) through integer conversions, which the
// reassociation flags of the build cannot fold away (an add-and-subtract of 1.5 * 2^23 could
// be).
inline Vec<float> lane_exp(Vec<float> x) {
  typedef Mask<float> I;
  const I under = x < -87.33654f;
  x = select(x > 88.37626f, splat(88.37626f), x);
  x = select(under, splat(-87.33654f), x);
  const Vec<float> y = x * 1.44269504088896341f + 0.5f;
  const Vec<float> t = __builtin_convertvector(__builtin_convertvector(y, I), Vec<float>);
  const Vec<float> n = select(t > y, t - 1.0f, t);  // floor(y): y may be negative
  Vec<float> r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  Vec<float> p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const I bits = (__builtin_convertvector(n, I) + 127) << 23;
  const Vec<float> scale = (Vec<float>)bits;  // same-size vector casts reinterpret the bits
  return select(under, Vec<float>{}, p * scale);
}

// exp(x) lane-wise for double: the library's, lane by lane (float64 is the exact-checks dtype,
// not the fast one).
inline Vec<double> lane_exp(Vec<double> x) {
  Vec<double> out;
  for (int l = 0; l < kLanes<double>; ++l) out[l] = std::exp(x[l]);
  return out;
}

}  // namespace chain
