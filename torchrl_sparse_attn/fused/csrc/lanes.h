// Lane vectors: one value per row of a block of kLanes rows, so that the row kernels of
// block_forward.h and block_backward.h work on kLanes rows at once, each row in its own lane.
//
// They are GCC / Clang vector extensions, not intrinsics: the compiler lowers a 16-lane vector
// to what the target has (one AVX-512 register of floats, two AVX2 ones, four SSE or NEON
// ones), so the same source builds on any machine that g++ or clang++ targets.  Every
// operation here is lane-wise; nothing mixes the lanes but transpose() and the few reductions
// over lanes (any / all), which run once per block step, not once per entry.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

namespace chain {

// Rows per block: 16 floats fill one AVX-512 register.
constexpr int kLanes = 16;

template <typename T>
struct LaneTypes;
template <>
struct LaneTypes<float> {
  typedef float vec __attribute__((vector_size(kLanes * sizeof(float))));
  typedef int32_t index;
  typedef index mask __attribute__((vector_size(kLanes * sizeof(float))));
};
template <>
struct LaneTypes<double> {
  typedef double vec __attribute__((vector_size(kLanes * sizeof(double))));
  typedef int64_t index;
  typedef index mask __attribute__((vector_size(kLanes * sizeof(double))));
};
// kLanes values of T; a comparison of two gives a Mask (all ones where true, 0 where false).
template <typename T>
using Vec = typename LaneTypes<T>::vec;
template <typename T>
using Mask = typename LaneTypes<T>::mask;
// The integer of a Mask lane (as wide as T).
template <typename T>
using Index = typename LaneTypes<T>::index;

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

// The lane indices 0, 1, ..., kLanes - 1 as a Mask-typed (integer) vector.
template <typename T>
inline Mask<T> lane_index() {
  Mask<T> idx;
  for (int l = 0; l < kLanes; ++l) idx[l] = l;
  return idx;
}

// Two-source lane shuffles with constant indices (0..15: a's lanes, 16..31: b's): the two
// compilers spell them differently.
#if defined(__clang__)
#define CHAIN_SHUFFLE16(T, a, b, F)                                                         \
  __builtin_shufflevector(a, b, F(0), F(1), F(2), F(3), F(4), F(5), F(6), F(7), F(8), F(9), \
                          F(10), F(11), F(12), F(13), F(14), F(15))
#else
#define CHAIN_SHUFFLE16(T, a, b, F)                                                          \
  __builtin_shuffle(a, b,                                                                    \
                    Mask<T>{F(0), F(1), F(2), F(3), F(4), F(5), F(6), F(7), F(8), F(9), F(10), \
                            F(11), F(12), F(13), F(14), F(15)})
#endif

// Rotations of the lanes by 8, 4, 2 and 1 (lane c takes lane c + k, wrapping around).
#define CHAIN_ROT8(c) (((c) + 8) % kLanes)
#define CHAIN_ROT4(c) (((c) + 4) % kLanes)
#define CHAIN_ROT2(c) (((c) + 2) % kLanes)
#define CHAIN_ROT1(c) (((c) + 1) % kLanes)

// The sum of the lanes of v: each step adds the vector rotated by half the lanes still summed.
template <typename T>
inline T lane_sum(Vec<T> v) {
  v += CHAIN_SHUFFLE16(T, v, v, CHAIN_ROT8);
  v += CHAIN_SHUFFLE16(T, v, v, CHAIN_ROT4);
  v += CHAIN_SHUFFLE16(T, v, v, CHAIN_ROT2);
  v += CHAIN_SHUFFLE16(T, v, v, CHAIN_ROT1);
  return v[0];
}

// Whether any lane of m is set (the same folding, with or).
template <typename T>
inline bool any(Mask<T> m) {
  m |= CHAIN_SHUFFLE16(T, m, m, CHAIN_ROT8);
  m |= CHAIN_SHUFFLE16(T, m, m, CHAIN_ROT4);
  m |= CHAIN_SHUFFLE16(T, m, m, CHAIN_ROT2);
  m |= CHAIN_SHUFFLE16(T, m, m, CHAIN_ROT1);
  return m[0] != 0;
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

template <typename V>
inline V lane_sqrt(V a) {
  V out;
  for (int l = 0; l < kLanes; ++l) out[l] = std::sqrt(a[l]);  // vectorized: sqrtps / sqrtpd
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
  for (int l = 0; l < kLanes; ++l) out[l] = std::exp(x[l]);
  return out;
}

}  // namespace chain
