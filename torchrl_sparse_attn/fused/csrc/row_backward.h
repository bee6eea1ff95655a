// The backward of the attention chain row by row, for rows of N >= kLanes<T> entries, vectorized
// along the row: the vector-Jacobian products have one or two row sums and no iteration, so
// they need no tile (whose transposes cost more than the sums here); block_backward.h does
// shorter rows.
//
// A row is read as one-vector chunks (block_tile.h's chunk_start: the last one ends at the row's
// end and overlaps the one before), the sums taking the last chunk's lanes that the one before
// already has as zeros (fresh_only), each store of an overlap writing the same values twice.
// (The overlap is zeroed in the values, not kept as a mask to combine with the comparisons:
// g++ built such combined masks bit by bit.)
#pragma once

#include <cstdint>
#include <cstring>

#include "block_forward.h"
#include "block_lanes.h"
#include "block_tile.h"
#include "lanes.h"

namespace chain {

// The one-vector chunks of a row of n >= kLanes<T> entries.
template <typename T>
struct RowChunks {
  explicit RowChunks(int64_t n)
      : count(chunk_count<T>(n)), overlap(static_cast<Index<T>>(kLanes<T> * count - n)) {}
  int64_t count;
  Index<T> overlap;  // the last chunk's first lanes, which the chunk before holds too

  // v (chunk c of a row) with the lanes that an earlier chunk holds too set to 0.
  Vec<T> fresh_only(Vec<T> v, int64_t c) const {
    return c + 1 < count ? v : select(lane_index<T>() >= overlap, v, Vec<T>{});
  }
};

// Which entries of chunk `at` of a row may be attended (self: the row's own key or -1; present:
// the sample's presence row or null).
template <typename T>
inline Mask<T> allowed_chunk(int64_t at, Index<T> self, const bool* present) {
  Mask<T> m = (lane_index<T>() + static_cast<Index<T>>(at)) != self;
  if (present != nullptr) {
    Bytes<T> b;
    std::memcpy(&b, present + at, sizeof b);
    m &= __builtin_convertvector(b, Mask<T>) != 0;
  }
  return m;
}

// Softmax: dz = p (g - sum(p g)) / sqrt(d).
template <typename T>
void softmax_row_vjp(const T* p, const T* g, T* dz, const RowChunks<T>& rc, int64_t n,
                     T inv_sqrt_d) {
  Vec<T> dot{};
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    dot += rc.fresh_only(load(p + at), c) * load(g + at);
  }
  const T d = lane_sum<T>(dot);
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    const Vec<T> pc = load(p + at);
    store(dz + at, pc * (load(g + at) - d) * inv_sqrt_d);
  }
}

// γ-sparsemax on the support S = {p > 0}: dz = (g - mean_S g) / (γ sqrt(d)) on S, 0 elsewhere;
// returns γ's gradient, -(sum(g p) - mean_S g) / γ, where kGammaGrad (else 0).
template <bool kGammaGrad, typename T>
T sparsemax_row_vjp(const T* p, const T* g, T* dz, const RowChunks<T>& rc, int64_t n,
                    T inv_gamma, T inv_sqrt_d) {
  Mask<T> count{};
  Vec<T> gs{}, gp{};
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    const Vec<T> pc = rc.fresh_only(load(p + at), c), gc = load(g + at);
    const Mask<T> in = pc > 0;
    count = select(in, count + 1, count);
    gs = select(in, gs + gc, gs);
    if (kGammaGrad) gp += gc * pc;
  }
  const T mean = lane_sum<T>(gs) / std::max(lane_sum<T>(as_values<T>(count)), T(1));
  const T scale = inv_gamma * inv_sqrt_d;
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    const Vec<T> pc = load(p + at);
    store(dz + at, select(pc > 0, (load(g + at) - mean) * scale, Vec<T>{}));
  }
  return kGammaGrad ? -(lane_sum<T>(gp) - mean) * inv_gamma : T(0);
}

// 1.5-entmax with r = sqrt(p): dz = (r g - r sum(r g) / sum(r)) / sqrt(d) (sum(r) >= 1 on a row
// with weights, 0 on an empty one); `r` holds n entries of scratch (r, taken once).
template <typename T>
void entmax15_row_vjp(const T* p, const T* g, T* dz, const RowChunks<T>& rc, int64_t n,
                      T inv_sqrt_d, T* r) {
  Vec<T> rs{}, rg{};
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    const Vec<T> r_at = lane_sqrt<T>(load(p + at));
    store(r + at, r_at);
    const Vec<T> fresh = rc.fresh_only(r_at, c);
    rs += fresh;
    rg += fresh * load(g + at);
  }
  const T ratio = lane_sum<T>(rg) / std::max(lane_sum<T>(rs), T(1));
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    const Vec<T> ra = load(r + at);
    store(dz + at, (ra * load(g + at) - ra * ratio) * inv_sqrt_d);
  }
}

// The regularizer's part: dz_j += 2 grad_reg / max(n_allowed, 1) z_j on the allowed keys (an
// overlap once: the last chunk's term is 0 there).
template <typename T>
void regularizer_row_vjp(const T* z, T* dz, const RowChunks<T>& rc, int64_t n, Index<T> self,
                         const bool* present, T grad_reg) {
  Vec<T> count{};
  for (int64_t c = 0; c < rc.count; ++c)
    count += rc.fresh_only(ones_where<T>(allowed_chunk<T>(chunk_start<T>(c, n), self, present)), c);
  const T coef = T(2) * grad_reg / std::max(lane_sum<T>(count), T(1));
  for (int64_t c = 0; c < rc.count; ++c) {
    const int64_t at = chunk_start<T>(c, n);
    const Vec<T> term = select(allowed_chunk<T>(at, self, present), coef * load(z + at), Vec<T>{});
    store(dz + at, load(dz + at) + rc.fresh_only(term, c));
  }
}

// The backward of rows [row0, row0 + rows) (rows <= kLanes<T>) of N >= kLanes<T> entries: as
// backward_block (block_backward.h); `r` holds N entries of scratch.
template <typename T>
void backward_rows(const ChainLayout& layout, int64_t row0, int rows, const T* logits,
                   const T* weights, const T* grad_w, const T* grad_reg, const bool* present,
                   const T* gamma, T sqrt_d, int64_t kind, T* grad_z, T* grad_gamma_rows, T* r) {
  const int64_t n = layout.keys;
  const BlockLanes<T> lanes = block_lanes(layout, row0, rows, present, gamma);
  const RowChunks<T> rc(n);
  const T inv_sqrt_d = T(1) / sqrt_d;
  for (int l = 0; l < rows; ++l) {
    const int64_t at = (row0 + l) * n;
    const T *p = weights + at, *g = grad_w + at;
    T* dz = grad_z + at;
    if (kind == kSoftmax) {
      softmax_row_vjp(p, g, dz, rc, n, inv_sqrt_d);
    } else if (kind == kSparsemax) {
      if (grad_gamma_rows != nullptr)
        grad_gamma_rows[row0 + l] =
            sparsemax_row_vjp<true>(p, g, dz, rc, n, lanes.inv_gamma[l], inv_sqrt_d);
      else
        sparsemax_row_vjp<false>(p, g, dz, rc, n, lanes.inv_gamma[l], inv_sqrt_d);
    } else {
      entmax15_row_vjp(p, g, dz, rc, n, inv_sqrt_d, r);
    }
    if (grad_reg != nullptr)
      regularizer_row_vjp(logits + at, dz, rc, n, lanes.self[l], lanes.present[l],
                          grad_reg[row0 + l]);
  }
}

}  // namespace chain
