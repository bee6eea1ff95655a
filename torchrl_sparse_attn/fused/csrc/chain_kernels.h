// The row kernels of the fused attention chain (see attention_chain.cpp), free of torch so that
// they compile in a second and can be checked for vectorization on their own
// (g++ -O3 -march=native -fopt-info-vec ...).
//
// One row is one (sample m, head h, query agent i) of the unscaled logits z_j = q_i . k_j.
// Forward: the allowed keys (j != i, key j present), the scores z_j / sqrt(d), the normalizer
// (softmax, gamma-sparsemax with the head's gamma, 1.5-entmax) and MAAC's regularizer, the mean
// of z_j^2 over the allowed keys.  Backward: the normalizer's closed-form vector-Jacobian
// product, the 1/sqrt(d), the regularizer's 2 z_j / n_allowed, and gamma's gradient per row.
//
// The loops are written so that g++ vectorizes them (-fassociative-math for the row sums, which
// then add in another order than the reference's: the results agree to float rounding); NaN
// and +inf are still detected (no -ffinite-math-only).  Subgradients are the reference's: the
// support of gamma-sparsemax is {p > 0} (an entry exactly at the threshold is out of it), and
// 1.5-entmax's r = sqrt(p) is 0 there.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace chain {

enum Kind : int64_t { kSoftmax = 0, kSparsemax = 1, kEntmax15 = 2 };
constexpr int kEntmaxMaxEvals = 24;  // as the reference (normalizers/_common.py)

// exp(x) for float without a libm call, so that a loop of it vectorizes: Cody-Waite range
// reduction and a degree-6 polynomial (Cephes' expf), ~1 ulp on [-87.3, 88.4]; anything below
// (-inf included) gives exactly 0.
inline float fast_exp(float x) {
  const bool under = x < -87.33654f;
  x = std::min(std::max(x, -87.33654f), 88.37626f);
  const float n = std::nearbyint(x * 1.44269504088896341f);
  float r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  const float scale = __builtin_bit_cast(float, bits);
  return under ? 0.0f : p * scale;
}
inline double fast_exp(double x) { return std::exp(x); }

// Maximum of a row of n >= 1 entries, in 8 independent lanes (a vectorizable reduction).
template <typename T>
inline T row_max(const T* x, int64_t n) {
  T lane[8];
  for (int k = 0; k < 8; ++k) lane[k] = -std::numeric_limits<T>::infinity();
  int64_t j = 0;
  for (; j + 8 <= n; j += 8)
    for (int k = 0; k < 8; ++k) lane[k] = x[j + k] > lane[k] ? x[j + k] : lane[k];
  for (; j < n; ++j) lane[0] = x[j] > lane[0] ? x[j] : lane[0];
  T m = lane[0];
  for (int k = 1; k < 8; ++k) m = lane[k] > m ? lane[k] : m;
  return m;
}

// 0/1 allowed keys of the row of query agent `self` (pres: the sample's [N] presence or null).
template <typename T>
inline T fill_allowed(int64_t n, const bool* pres, int64_t self, T* allowed) {
  T cnt = 0;
  for (int64_t j = 0; j < n; ++j) {
    const bool a = (j != self) && (pres == nullptr || pres[j]);
    allowed[j] = a ? T(1) : T(0);
    cnt += allowed[j];
  }
  return cnt;
}

// 1.5-entmax: r0 = max((x - max) / 2 + 1, 0) in, r = max(r0 - 1 - tau, 0) out (p = r^2).  The
// reference's sort-free search (normalizers/_entmax.py: closed forms alternating around the
// threshold, a Newton step where a closed form has no root), then the sort-based algorithm of
// Peters et al. for a row still open after kEntmaxMaxEvals evaluations.
// r = max(r0 - d, 0) and its support size, sum and sum of squares.
template <typename T>
inline void entmax_stats(const T* __restrict r0, T* __restrict r, int64_t n, T d, T& c, T& s1,
                         T& s2) {
  T cc = 0, a1 = 0, a2 = 0;
  for (int64_t j = 0; j < n; ++j) {
    const T t = r0[j] - d;
    const T v = t > 0 ? t : T(0);  // not std::max: that blocks g++'s vectorizer here
    r[j] = v;
    cc += v > 0 ? T(1) : T(0);
    a1 += v;
    a2 += v * v;
  }
  c = cc, s1 = a1, s2 = a2;
}

template <typename T>
void entmax_row(const T* r0, T* r, int64_t n) {
  auto stats = [&](T d, T& c, T& s1, T& s2) { entmax_stats(r0, r, n, d, c, s1, s2); };
  T d = 0, c, s1, s2;
  stats(d, c, s1, s2);
  if (c <= 1) return;
  for (int evals = 1; evals < kEntmaxMaxEvals; ++evals) {
    const T q = s2 - T(1);
    const T disc = s1 * s1 - c * q;
    const bool closed = disc >= 0;
    const bool lower = q >= 0;
    const T t = q / (std::sqrt(std::max(disc, T(0))) + s1);
    const T newton = (s2 - std::sqrt(s2)) / s1;
    d = d + (closed ? t : newton);
    T c_new;
    stats(d, c_new, s1, s2);
    if (closed && (c_new == c || (c <= 2 && lower))) return;
    c = c_new;
  }
  std::vector<T> xs(r0, r0 + n);
  for (auto& v : xs) v -= T(1);
  std::sort(xs.begin(), xs.end(), [](T a, T b) { return a > b; });
  T csum = 0, csq = 0, tau = 0;
  for (int64_t k = 0; k < n; ++k) {
    csum += xs[k];
    csq += xs[k] * xs[k];
    const T kk = T(k + 1);
    const T mean = csum / kk;
    const T delta = std::max((T(1) - (csq - csum * mean)) / kk, T(0));
    const T tau_k = mean - std::sqrt(delta);
    if (tau_k <= xs[k] || k == 0) tau = tau_k;
  }
  for (int64_t j = 0; j < n; ++j) r[j] = std::max(r0[j] - T(1) - tau, T(0));
}

// Row buffers are padded to a multiple of 16 entries (-inf scores, 0 masses), so that the
// vectorized loops over them run whole vectors only.
inline int64_t padded(int64_t n) { return (n + 15) / 16 * 16; }

// Forward of rows [begin, end) of [M, H, Q, N] (Q query rows of N keys; the self mask, where
// self_mask, hides key i from query row i); `scratch` holds 3 padded(N) entries.  Returns the
// flags of bad allowed scores (1: NaN, 2: +inf).
template <typename T>
int forward_rows(int64_t begin, int64_t end, const T* logits, const bool* present, const T* gamma,
                 T* weights, T* reg, int64_t H, int64_t Q, int64_t N, bool self_mask, T sqrt_d,
                 int64_t kind, T* scratch) {
  const int64_t NP = padded(N);
  T* allowed = scratch;
  T* x = scratch + NP;
  T* tmp = scratch + 2 * NP;
  const T neg_inf = -std::numeric_limits<T>::infinity();
  int bad = 0;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t m = row / (H * Q);
    const int64_t h = (row / Q) % H;
    const int64_t self = self_mask ? row % Q : -1;
    const T* z = logits + row * N;
    T* p = weights + row * N;
    const T n_allowed = fill_allowed(N, present ? present + m * N : nullptr, self, allowed);
    T acc = 0;
    int nan = 0, pinf = 0;
    for (int64_t j = 0; j < N; ++j) {
      const bool a = allowed[j] > 0;
      const T v = a ? z[j] / sqrt_d : neg_inf;  // the reference's division, not a product
      x[j] = v;
      acc += a ? z[j] * z[j] : T(0);
      nan |= (v != v) ? 1 : 0;
      pinf |= (v == -neg_inf) ? 1 : 0;
    }
    for (int64_t j = N; j < NP; ++j) x[j] = neg_inf;
    if (reg != nullptr) reg[row] = acc / std::max(n_allowed, T(1));
    const T mx = row_max(x, NP);
    if (nan | pinf) {
      bad |= nan | (pinf << 1);
      for (int64_t j = 0; j < N; ++j) p[j] = 0;
      continue;
    }
    if (mx == neg_inf) {  // nothing to attend: zeros
      for (int64_t j = 0; j < N; ++j) p[j] = 0;
      continue;
    }
    if (kind == kSoftmax) {
      T s = 0;
      for (int64_t j = 0; j < NP; ++j) {
        const T e = fast_exp(x[j] - mx);
        tmp[j] = e;
        s += e;
      }
      const T inv = T(1) / s;
      for (int64_t j = 0; j < N; ++j) p[j] = tmp[j] * inv;
    } else if (kind == kSparsemax) {
      const T g = gamma[h];
      for (int64_t j = 0; j < NP; ++j) x[j] = (x[j] - mx) / g;  // the top entry at exactly 0
      // Michelot's iteration from tau = -1, a lower bound (the top entry alone has mass
      // 0 - tau <= 1); each closed form on the current support is a lower bound again and the
      // supports shrink, so an unchanged support size ends it, exactly.
      T c = 0, s = 0;
      for (int64_t j = 0; j < NP; ++j) {
        const bool in = x[j] > T(-1);
        c += in ? T(1) : T(0);
        s += in ? x[j] : T(0);
      }
      T tau = -1;
      for (int64_t it = 0; it <= N; ++it) {
        const T t = (s - T(1)) / c;
        T c2 = 0, s2 = 0;
        for (int64_t j = 0; j < NP; ++j) {
          const bool in = x[j] > t;
          c2 += in ? T(1) : T(0);
          s2 += in ? x[j] : T(0);
        }
        tau = t;
        if (c2 == c) break;
        c = c2;
        s = s2;
      }
      for (int64_t j = 0; j < N; ++j) p[j] = std::max(x[j] - tau, T(0));
    } else {
      for (int64_t j = 0; j < NP; ++j) {
        const T v = (x[j] - mx) * T(0.5) + T(1);
        x[j] = v > 0 ? v : T(0);  // -inf and the padding: 0
      }
      entmax_row(x, tmp, NP);
      for (int64_t j = 0; j < N; ++j) p[j] = tmp[j] * tmp[j];
    }
  }
  return bad;
}

// Backward of rows [begin, end); `scratch` holds N entries.  grad_reg and grad_gamma_rows may
// be null (no regularizer gradient; no gamma gradient wanted).
template <typename T>
void backward_rows(int64_t begin, int64_t end, const T* logits, const T* weights, const T* grad_w,
                   const T* grad_reg, const bool* present, const T* gamma, T* grad_z,
                   T* grad_gamma_rows, int64_t H, int64_t Q, int64_t N, bool self_mask, T sqrt_d,
                   int64_t kind, T* scratch) {
  T* allowed = scratch;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t m = row / (H * Q);
    const int64_t h = (row / Q) % H;
    const int64_t self = self_mask ? row % Q : -1;
    const T* z = logits + row * N;
    const T* p = weights + row * N;
    const T* g = grad_w + row * N;
    T* dz = grad_z + row * N;
    if (kind == kSoftmax) {
      T dot = 0;
      for (int64_t j = 0; j < N; ++j) dot += p[j] * g[j];
      for (int64_t j = 0; j < N; ++j) dz[j] = p[j] * (g[j] - dot) / sqrt_d;
    } else if (kind == kSparsemax) {
      T c = 0, gs = 0, gp = 0;
      for (int64_t j = 0; j < N; ++j) {
        const bool in = p[j] > 0;
        c += in ? T(1) : T(0);
        gs += in ? g[j] : T(0);
        gp += g[j] * p[j];
      }
      const T gbar = gs / std::max(c, T(1));
      const T gm = gamma[h];
      for (int64_t j = 0; j < N; ++j) dz[j] = p[j] > 0 ? (g[j] - gbar) / gm / sqrt_d : T(0);
      if (grad_gamma_rows != nullptr) grad_gamma_rows[row] = -(gp - gbar) / gm;
    } else {
      T rs = 0, rg = 0;
      for (int64_t j = 0; j < N; ++j) {
        const T r = std::sqrt(p[j]);
        rs += r;
        rg += r * g[j];
      }
      const T ratio = rg / std::max(rs, T(1));
      for (int64_t j = 0; j < N; ++j) {
        const T r = std::sqrt(p[j]);
        dz[j] = (r * g[j] - r * ratio) / sqrt_d;
      }
    }
    if (grad_reg != nullptr) {
      const T n_allowed = fill_allowed(N, present ? present + m * N : nullptr, self, allowed);
      const T coef = T(2) * grad_reg[row] / std::max(n_allowed, T(1));
      for (int64_t j = 0; j < N; ++j) dz[j] += allowed[j] > 0 ? coef * z[j] : T(0);
    }
  }
}

}  // namespace chain
