// The forward of the attention chain for a block of kLanes<T> rows at once, each row in its own
// lane of the block's tile (block_tile.h): the scale and the masks, MAAC's regularizer, and
// the normalizer, with every reduction over a row a lane-wise sum over the tile's N vectors.
//
// The normalizers' thresholds are found per lane by the exact iterations of the reference
// (normalizers/_sparsemax.py, normalizers/_entmax.py), all lanes stepping together until the
// last one is done (a finished lane keeps its threshold): γ-sparsemax by Michelot's iteration,
// whose last step is the closed form on the final support, 1.5-entmax by closed forms that
// alternate around the threshold until one lands on the support it came from.  Subgradients
// are the reference's: the support of γ-sparsemax is {p > 0} (an entry exactly at the
// threshold is out of it), and 1.5-entmax's r = sqrt(p) is 0 there.
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

#include "block_lanes.h"
#include "block_tile.h"
#include "entmax_sorted.h"
#include "lanes.h"

namespace chain {

enum Kind : int64_t { kSoftmax = 0, kSparsemax = 1, kEntmax15 = 2 };
constexpr int kEntmaxMaxEvals = 24;  // as the reference (normalizers/_common.py)

// What the scale-and-mask pass leaves besides the scores: each lane's maximum score, whether
// the lane has something to normalize (an allowed, finite maximum and no bad score), and the
// flags of bad allowed scores (1: NaN, 2: +inf) over the block.
template <typename T>
struct Scores {
  Vec<T> max;
  Mask<T> live;
  int flags;
};

// tile[j] <- z_j / sqrt(d) where allowed, -inf elsewhere; reg_rows[l] <- the mean of z_j^2 over
// the allowed keys of lane l (0 for none) when kReg.  kDivide: divide by sqrt(d) as the
// reference does, or (where 1 / sqrt(d) is a power of two, as for d = 1, so that the product is
// the same number) multiply by inv_sqrt_d.
template <bool kDivide, bool kReg, typename T>
Scores<T> scale_and_mask(Vec<T>* tile, int64_t n, const BlockLanes<T>& lanes, T sqrt_d,
                         T inv_sqrt_d, T* reg_rows) {
  const T inf = std::numeric_limits<T>::infinity();
  const Vec<T> neg_inf = splat(-inf);
  Vec<T> mx = neg_inf, squares{};
  Mask<T> count{}, nan{}, pinf{};
  for (int64_t j = 0; j < n; ++j) {
    const Mask<T> a = lanes.allowed(j);
    const Vec<T> z = tile[j];
    const Vec<T> x = select(a, kDivide ? z / sqrt_d : z * inv_sqrt_d, neg_inf);
    tile[j] = x;
    mx = lane_max(mx, x);
    if (kReg) {
      squares += select(a, z * z, Vec<T>{});
      count -= a;
    }
    nan |= a & (z != z);
    pinf |= x == inf;
  }
  if (kReg) {
    const Vec<T> reg = squares / lane_max(as_values<T>(count), splat<T>(1));
    for (int l = 0; l < lanes.rows; ++l) reg_rows[l] = reg[l];
  }
  const Mask<T> bad = nan | pinf;
  return {mx, (mx > -inf) & ~bad, (any<T>(nan) ? 1 : 0) | (any<T>(pinf) ? 2 : 0)};
}

// Softmax: tile[j] <- exp(x_j - max) on live lanes, 0 elsewhere; returns the factor that
// normalizes them, 1 / sum_j exp(x_j - max) (0 on the lanes that are not live).
template <typename T>
Vec<T> softmax_lanes(Vec<T>* tile, int64_t n, const Scores<T>& s) {
  const Vec<T> neg_inf = splat(-std::numeric_limits<T>::infinity());
  const Vec<T> mx = select(s.live, s.max, Vec<T>{});
  Vec<T> sum0{}, sum1{};  // two sums, so that each add waits on one of every two before it
  for (int64_t j = 0; j < n; ++j) {
    const Vec<T> e = lane_exp(select(s.live, tile[j], neg_inf) - mx);
    tile[j] = e;
    (j % 2 ? sum1 : sum0) += e;
  }
  return select(s.live, T(1) / lane_max(sum0 + sum1, splat<T>(1)), Vec<T>{});  // the top: 1
}

// The support size and sum of u over {u > t}, lane-wise, in two sets of sums (even and odd
// entries), so that each add waits on one of every two before it.
template <typename T>
inline void support_sums(const Vec<T>* u, int64_t n, Vec<T> t, Vec<T>& count, Vec<T>& sum) {
  Mask<T> c0{}, c1{};
  Vec<T> s0{}, s1{};
  int64_t j = 0;
  // Written as merges (x = in ? x + y : x): AVX-512 then adds under the comparison's mask.
  for (; j + 2 <= n; j += 2) {
    const Vec<T> u0 = u[j], u1 = u[j + 1];
    const Mask<T> in0 = u0 > t, in1 = u1 > t;
    c0 = select(in0, c0 + 1, c0), c1 = select(in1, c1 + 1, c1);
    s0 = select(in0, s0 + u0, s0), s1 = select(in1, s1 + u1, s1);
  }
  if (j < n) {
    const Mask<T> in = u[j] > t;
    c0 = select(in, c0 + 1, c0);
    s0 = select(in, s0 + u[j], s0);
  }
  count = as_values<T>(c0 + c1), sum = s0 + s1;
}

// γ-sparsemax: u_j = (x_j - max) / γ has its top entry at exactly 0, so the threshold tau of
// sum(max(u - tau, 0)) = 1 lies in [-1, 0).  Michelot's iteration from the lower bound -1:
// the closed form (sum_S u - 1) / |S| on the current support S is a lower bound again, with a
// smaller support, so a step that leaves the support size unchanged has found tau exactly.  A
// support of at most two entries is final after one step (the smaller entry of a pair above a
// lower bound stays above the pair's closed form).  tile[j] <- u_j; returns tau (p = max(u -
// tau, 0)).
template <typename T>
Vec<T> sparsemax_lanes(Vec<T>* tile, int64_t n, const Scores<T>& s, Vec<T> inv_gamma) {
  const Vec<T> neg_inf = splat(-std::numeric_limits<T>::infinity());
  const Vec<T> mx = select(s.live, s.max, Vec<T>{});
  // (x - max) / γ as a product with 1 / γ, as the reference.
  for (int64_t j = 0; j < n; ++j) tile[j] = select(s.live, (tile[j] - mx) * inv_gamma, neg_inf);
  Vec<T> tau = splat<T>(-1), count, sum;
  support_sums<T>(tile, n, tau, count, sum);
  Mask<T> open = s.live & (count > 1);  // the top entry alone: tau = -1
  for (int64_t step = 0; step <= n && any<T>(open); ++step) {
    const Vec<T> t = (sum - T(1)) / lane_max(count, splat<T>(1));
    tau = select(open, t, tau);
    const Mask<T> pair = count <= 2;
    Vec<T> next_count, next_sum;
    support_sums<T>(tile, n, t, next_count, next_sum);
    open &= ~(pair | (next_count == count));
    count = next_count, sum = next_sum;
  }
  return tau;
}

// 1.5-entmax's sums at shift d: the support size, sum and sum of squares of max(r0 - d, 0),
// as merges under the support's mask (see support_sums), in two sets of sums.
template <typename T>
inline void entmax_sums(const Vec<T>* r0, int64_t n, Vec<T> d, Vec<T>& count, Vec<T>& s1,
                        Vec<T>& s2) {
  Mask<T> c0{}, c1{};
  Vec<T> a0{}, a1{}, q0{}, q1{};
  int64_t j = 0;
  for (; j + 2 <= n; j += 2) {
    const Vec<T> t0 = r0[j] - d, t1 = r0[j + 1] - d;
    const Mask<T> in0 = t0 > 0, in1 = t1 > 0;
    c0 = select(in0, c0 + 1, c0), c1 = select(in1, c1 + 1, c1);
    a0 = select(in0, a0 + t0, a0), a1 = select(in1, a1 + t1, a1);
    q0 = select(in0, q0 + t0 * t0, q0), q1 = select(in1, q1 + t1 * t1, q1);
  }
  if (j < n) {
    const Vec<T> t = r0[j] - d;
    const Mask<T> in = t > 0;
    c0 = select(in, c0 + 1, c0);
    a0 = select(in, a0 + t, a0);
    q0 = select(in, q0 + t * t, q0);
  }
  count = as_values<T>(c0 + c1), s1 = a0 + a1, s2 = q0 + q1;
}

// 1.5-entmax: r0_j = max((x_j - max) / 2 + 1, 0) is the row relative to tau0 = -1, and p_j =
// max(r0_j - d, 0)^2 for the shift d in [0, 1) with sum(p) = 1.  The reference's search: at
// each point, the closed form on its support (the smaller root of c t^2 - 2 s1 t + s2 - 1,
// written without cancellation), or Newton's step on ||r|| - 1 where that has no root; a point
// below the threshold has a superset of the final support and its closed form lands above, a
// point above a subset and its closed form lands below, so the search alternates, and a closed
// form whose support has the size it came from is exact (as is one from a pair below the
// threshold).  Lanes still open after max_evals evaluations (kEntmaxMaxEvals but in tests)
// take the sort-based threshold (`column` and `sorted`: n entries of scratch each).  tile[j] <-
// r0_j; returns d.
template <typename T>
Vec<T> entmax15_lanes(Vec<T>* tile, int64_t n, const Scores<T>& s, int max_evals, T* column,
                      T* sorted) {
  const Vec<T> mx = select(s.live, s.max, Vec<T>{});
  for (int64_t j = 0; j < n; ++j)
    tile[j] = select(s.live, positive_part((tile[j] - mx) * T(0.5) + T(1)), Vec<T>{});
  Vec<T> d{}, count, s1, s2;
  entmax_sums<T>(tile, n, d, count, s1, s2);
  Mask<T> open = s.live & (count > 1);  // the top entry alone: d = 0
  for (int evals = 1; evals < max_evals && any<T>(open); ++evals) {
    const Vec<T> q = s2 - T(1);
    const Vec<T> disc = s1 * s1 - count * q;
    const Mask<T> closed = disc >= 0;
    const Mask<T> pair_below = (count <= 2) & (q >= 0);
    const Vec<T> t = q / (lane_sqrt<T>(lane_max(disc, Vec<T>{})) + s1);
    const Vec<T> newton = (s2 - lane_sqrt<T>(s2)) / s1;
    d = select(open, d + select(closed, t, newton), d);
    Vec<T> next_count;
    entmax_sums<T>(tile, n, d, next_count, s1, s2);
    open &= ~(closed & ((next_count == count) | pair_below));
    count = next_count;
  }
  for (int l = 0; l < kLanes<T> && any<T>(open); ++l) {
    if (!open[l]) continue;
    for (int64_t j = 0; j < n; ++j) column[j] = tile[j][l];
    d[l] = entmax_sorted_shift(column, n, sorted);
  }
  return d;
}

// Whether x * (1 / y) is x / y for every x: 1 / y a power of two, as y is.
template <typename T>
inline bool exact_inverse(T y) {
  int e;
  return std::frexp(y, &e) == T(0.5);
}

// scale_and_mask with a product where it is exact, and the regularizer only where wanted.
template <typename T>
Scores<T> scale_and_mask_as_needed(Vec<T>* tile, int64_t n, const BlockLanes<T>& lanes, T sqrt_d,
                                   T* reg_rows) {
  const T inv = T(1) / sqrt_d;
  if (!exact_inverse(sqrt_d))
    return reg_rows ? scale_and_mask<true, true>(tile, n, lanes, sqrt_d, inv, reg_rows)
                    : scale_and_mask<true, false>(tile, n, lanes, sqrt_d, inv, reg_rows);
  return reg_rows ? scale_and_mask<false, true>(tile, n, lanes, sqrt_d, inv, reg_rows)
                  : scale_and_mask<false, false>(tile, n, lanes, sqrt_d, inv, reg_rows);
}

// The forward of rows [row0, row0 + rows) (rows <= kLanes<T>) of [M, H, Q, N]: weights, and the
// regularizer's rows where reg is not null (entmax_evals: 1.5-entmax's max_evals).  `tile`
// holds N lane vectors, `staging` kLanes<T> * N entries, `column` and `sorted` N each.  Returns the
// flags of bad allowed scores.
template <typename T>
int forward_block(const ChainLayout& layout, int64_t row0, int rows, const T* logits,
                  const bool* present, const T* gamma, T sqrt_d, int64_t kind, int entmax_evals,
                  T* weights, T* reg, Vec<T>* tile, T* staging, T* column, T* sorted) {
  const int64_t n = layout.keys;
  const BlockLanes<T> lanes = block_lanes(layout, row0, rows, present, gamma);
  load_tile(logits + row0 * n, n, rows, tile, staging);
  T* reg_rows = reg ? reg + row0 : nullptr;
  const Scores<T> s = scale_and_mask_as_needed(tile, n, lanes, sqrt_d, reg_rows);
  T* out = weights + row0 * n;
  if (kind == kSoftmax) {
    const Vec<T> inv = softmax_lanes(tile, n, s);
    store_tile(tile, n, rows, out, [&](Vec<T> e) { return e * inv; });
  } else if (kind == kSparsemax) {
    const Vec<T> tau = sparsemax_lanes(tile, n, s, lanes.inv_gamma);
    store_tile(tile, n, rows, out, [&](Vec<T> u) { return positive_part(u - tau); });
  } else {
    const Vec<T> d = entmax15_lanes(tile, n, s, entmax_evals, column, sorted);
    store_tile(tile, n, rows, out, [&](Vec<T> r0) {
      const Vec<T> r = positive_part(r0 - d);
      return r * r;
    });
  }
  return s.flags;
}

}  // namespace chain
