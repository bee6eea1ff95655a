// The attention's two products at small agent counts, on agent-major tensors, without the
// [M, H, N, dh] layout copies that a batched matmul needs and without its per-matrix call.
//
// At MAAC's 8 agents the logits q_i . k_j and the attended values sum_j w_ij v_j are 4096
// matrices of 8 x 8 x 32 per batch of 1024: torch's bmm spends ~0.8 us of call overhead on
// each (4-10 GFLOP/s, benchmarks/results/update_by_shape.md) and the permute to the heads
// layout copies q, k and v first. Here every (m, h) is one small loop nest over the rows
// of the agent-major [N, M, H * dh] inputs, in place.
#pragma once

#include <cstdint>

namespace chain {

// out[m, h, i, j] = sum_d a[i, m, h * dh + d] * b[j, m, h * dh + d] for one (m, h):
// a, b: [N, M, C] agent-major (row stride M * C between agents), out: N x N' (row-major).
// Four keys at a time: four independent sums over d per pass keep the multiply-adds busy
// while each sum's final fold across the vector lanes waits.
template <typename T>
inline void pair_dots_mh(const T* a, const T* b, int64_t n_a, int64_t n_b, int64_t agent_stride,
                         int64_t dh, T* out) {
  for (int64_t i = 0; i < n_a; ++i) {
    const T* ai = a + i * agent_stride;
    T* oi = out + i * n_b;
    int64_t j = 0;
    for (; j + 4 <= n_b; j += 4) {
      const T* b0 = b + j * agent_stride;
      const T* b1 = b0 + agent_stride;
      const T* b2 = b1 + agent_stride;
      const T* b3 = b2 + agent_stride;
      T s0 = 0, s1 = 0, s2 = 0, s3 = 0;
#pragma GCC ivdep
      for (int64_t d = 0; d < dh; ++d) {
        const T x = ai[d];
        s0 += x * b0[d];
        s1 += x * b1[d];
        s2 += x * b2[d];
        s3 += x * b3[d];
      }
      oi[j] = s0;
      oi[j + 1] = s1;
      oi[j + 2] = s2;
      oi[j + 3] = s3;
    }
    for (; j < n_b; ++j) {
      const T* bj = b + j * agent_stride;
      T acc = 0;
#pragma GCC ivdep
      for (int64_t d = 0; d < dh; ++d) acc += ai[d] * bj[d];
      oi[j] = acc;
    }
  }
}

// out[i, m, h * dh + d] = sum_j w[m, h, i, j] * x[j, m, h * dh + d] for one (m, h): w is
// N_out x N_in row-major, x and out agent-major.
template <typename T>
inline void weighted_sum_mh(const T* w, const T* x, int64_t n_out, int64_t n_in,
                            int64_t agent_stride, int64_t dh, T* out) {
  for (int64_t i = 0; i < n_out; ++i) {
    T* oi = out + i * agent_stride;
    const T* wi = w + i * n_in;
    for (int64_t d = 0; d < dh; ++d) oi[d] = 0;
    for (int64_t j = 0; j < n_in; ++j) {
      const T wij = wi[j];
      const T* xj = x + j * agent_stride;
#pragma GCC ivdep
      for (int64_t d = 0; d < dh; ++d) oi[d] += wij * xj[d];
    }
  }
}

// The transposed form, out[j, m, h * dh + d] = sum_i w[m, h, i, j] * x[i, m, h * dh + d] for
// one (m, h) (the backward's W^T): w is N_in x N_out row-major, read along its rows; each input
// row x_i is spread over the N_out rows of a contiguous scratch `acc` (N_out x dh), copied to
// the agent-major output at the end: the output rows themselves lie M * C apart, a multiple of
// 4 KiB, and updating them in turn ran 3x slower than the untransposed form (measured).
template <typename T>
inline void weighted_sum_t_mh(const T* w, const T* x, int64_t n_in, int64_t n_out,
                              int64_t agent_stride, int64_t dh, T* out, T* acc) {
  for (int64_t e = 0; e < n_out * dh; ++e) acc[e] = 0;
  for (int64_t i = 0; i < n_in; ++i) {
    const T* xi = x + i * agent_stride;
    const T* wi = w + i * n_out;
    for (int64_t j = 0; j < n_out; ++j) {
      const T wij = wi[j];
      T* aj = acc + j * dh;
#pragma GCC ivdep
      for (int64_t d = 0; d < dh; ++d) aj[d] += wij * xi[d];
    }
  }
  for (int64_t j = 0; j < n_out; ++j) {
    T* oj = out + j * agent_stride;
    const T* aj = acc + j * dh;
    for (int64_t d = 0; d < dh; ++d) oj[d] = aj[d];
  }
}

}  // namespace chain
