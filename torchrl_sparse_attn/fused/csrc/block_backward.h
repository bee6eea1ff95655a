// The backward of the attention chain for a block of kLanes<T> rows at once (see block_forward.h):
// the normalizer's closed-form vector-Jacobian product, the 1/sqrt(d), the regularizer's
// 2 z_j / n_allowed, and γ's gradient per row, every row sum a lane-wise sum over the tiles.
#pragma once

#include <cstdint>

#include "block_forward.h"
#include "block_lanes.h"
#include "block_tile.h"
#include "lanes.h"

namespace chain {

// Softmax: dz = p (g - sum(p g)) / sqrt(d), into g's tile.
template <typename T>
void softmax_vjp(const Vec<T>* p, Vec<T>* g, int64_t n, T inv_sqrt_d) {
  Vec<T> dot{};
  for (int64_t j = 0; j < n; ++j) dot += p[j] * g[j];
  for (int64_t j = 0; j < n; ++j) g[j] = p[j] * (g[j] - dot) * inv_sqrt_d;
}

// γ-sparsemax on the support S = {p > 0}: dz = (g - mean_S g) / (γ sqrt(d)) on S, 0 elsewhere,
// into g's tile; dgamma_rows[l] <- -(sum(g p) - mean_S g) / γ when not null.
template <typename T>
void sparsemax_vjp(const Vec<T>* p, Vec<T>* g, int64_t n, const BlockLanes<T>& lanes,
                   T inv_sqrt_d, T* dgamma_rows) {
  Vec<T> count{}, gs{}, gp{};
  for (int64_t j = 0; j < n; ++j) {
    const Mask<T> in = p[j] > 0;
    count += ones_where<T>(in);
    gs += select(in, g[j], Vec<T>{});
    gp += g[j] * p[j];
  }
  const Vec<T> mean = gs / lane_max(count, splat<T>(1));
  const Vec<T> scale = lanes.inv_gamma * inv_sqrt_d;
  for (int64_t j = 0; j < n; ++j) g[j] = select(p[j] > 0, (g[j] - mean) * scale, Vec<T>{});
  if (dgamma_rows != nullptr) {
    const Vec<T> dgamma = -(gp - mean) * lanes.inv_gamma;
    for (int l = 0; l < lanes.rows; ++l) dgamma_rows[l] = dgamma[l];
  }
}

// 1.5-entmax with r = sqrt(p): dz = (r g - r sum(r g) / sum(r)) / sqrt(d), into g's tile (sum(r)
// >= 1 on a row with weights, 0 on an empty one, whose r are all 0).
template <typename T>
void entmax15_vjp(const Vec<T>* p, Vec<T>* g, int64_t n, T inv_sqrt_d) {
  Vec<T> rs{}, rg{};
  for (int64_t j = 0; j < n; ++j) {
    const Vec<T> r = lane_sqrt<T>(p[j]);
    rs += r;
    rg += r * g[j];
  }
  const Vec<T> ratio = rg / lane_max(rs, splat<T>(1));
  for (int64_t j = 0; j < n; ++j) {
    const Vec<T> r = lane_sqrt<T>(p[j]);
    g[j] = (r * g[j] - r * ratio) * inv_sqrt_d;
  }
}

// The regularizer's part: dz_j += 2 grad_reg / max(n_allowed, 1) z_j on the allowed keys.
template <typename T>
void regularizer_vjp(const Vec<T>* z, Vec<T>* dz, int64_t n, const BlockLanes<T>& lanes,
                     const T* grad_reg_rows) {
  Vec<T> count{}, grad{};
  for (int64_t j = 0; j < n; ++j) count += ones_where<T>(lanes.allowed(j));
  for (int l = 0; l < lanes.rows; ++l) grad[l] = grad_reg_rows[l];
  const Vec<T> coef = T(2) * grad / lane_max(count, splat<T>(1));
  for (int64_t j = 0; j < n; ++j)
    dz[j] += select(lanes.allowed(j), coef * z[j], Vec<T>{});
}

// The backward of rows [row0, row0 + rows) (rows <= kLanes<T>); grad_reg and grad_gamma_rows may
// be null (no regularizer gradient; no γ gradient wanted).  `tiles` holds 3 N lane vectors,
// `staging` kLanes<T> * N entries.
template <typename T>
void backward_block(const ChainLayout& layout, int64_t row0, int rows, const T* logits,
                    const T* weights, const T* grad_w, const T* grad_reg, const bool* present,
                    const T* gamma, T sqrt_d, int64_t kind, T* grad_z, T* grad_gamma_rows,
                    Vec<T>* tiles, T* staging) {
  const int64_t n = layout.keys;
  const BlockLanes<T> lanes = block_lanes(layout, row0, rows, present, gamma);
  Vec<T>* p = tiles;
  Vec<T>* g = tiles + n;
  load_tile(weights + row0 * n, n, rows, p, staging);
  load_tile(grad_w + row0 * n, n, rows, g, staging);
  const T inv_sqrt_d = T(1) / sqrt_d;
  if (kind == kSoftmax)
    softmax_vjp(p, g, n, inv_sqrt_d);
  else if (kind == kSparsemax)
    sparsemax_vjp(p, g, n, lanes, inv_sqrt_d,
                  grad_gamma_rows ? grad_gamma_rows + row0 : nullptr);
  else
    entmax15_vjp(p, g, n, inv_sqrt_d);
  if (grad_reg != nullptr) {
    Vec<T>* z = tiles + 2 * n;
    load_tile(logits + row0 * n, n, rows, z, staging);
    regularizer_vjp(z, g, n, lanes, grad_reg + row0);
  }
  store_tile(g, n, rows, grad_z + row0 * n);
}

}  // namespace chain
