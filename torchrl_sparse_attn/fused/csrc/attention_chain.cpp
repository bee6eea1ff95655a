// The attention chain of MAAC's critic fused row by row on CPU (see ../_cpp.py).
//
// One row is one (sample m, head h, query agent i) of the unscaled logits q_i . k_j
// ([M, H, N, N], contiguous).  Forward, per row: the allowed keys (j != i and key j present),
// the scaled scores z_j / sqrt(d), the normalizer (softmax, gamma-sparsemax with one gamma per
// head, 1.5-entmax) and MAAC's regularizer of the unscaled logits, the mean of z_j^2 over the
// allowed keys.  Backward, per row: the normalizer's closed-form vector-Jacobian product, the
// 1/sqrt(d), the regularizer's gradient 2 z_j / n_allowed, and gamma's gradient per row.  No
// [M, H, N, N] temporary is written besides the outputs; every row works in a small buffer.
//
// Subgradients (where the Jacobian jumps) are those of the reference normalizers: the support
// of gamma-sparsemax is {p > 0}, so an entry exactly at the threshold (a tie with tau) is out
// of it; 1.5-entmax's r = sqrt(p) is 0 there.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace {

enum Kind : int64_t { kSoftmax = 0, kSparsemax = 1, kEntmax15 = 2 };
constexpr int kEntmaxMaxEvals = 24;  // as the reference (_common._ENTMAX_MAX_EVALS)

// exp(x) for float, vectorizable (no branches, no libm call): Cody-Waite range reduction and
// a degree-6 polynomial, ~1 ulp on [-87, 88]; -inf (and anything below -87.3) gives exactly 0.
inline float fast_exp(float x) {
  const float lo = -87.33654f;
  const float hi = 88.37626f;
  const bool under = x < lo;
  x = std::min(std::max(x, lo), hi);
  // round to nearest by the 1.5 * 2^23 trick (|x log2 e| < 2^22 here), which vectorizes
  const float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  float r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return under ? 0.0f : p * scale;
}
inline double fast_exp(double x) { return std::exp(x); }

template <typename T>
struct RowCtx {
  int64_t n;        // keys per row
  const bool* pres; // [N] presence of sample m's agents, or nullptr
  int64_t self;     // the query agent (never attended)
};

// allowed[j] as 0/1 in T, and its count
template <typename T>
inline T fill_allowed(const RowCtx<T>& c, T* allowed) {
  T cnt = 0;
  for (int64_t j = 0; j < c.n; ++j) {
    const bool a = (j != c.self) && (c.pres == nullptr || c.pres[j]);
    allowed[j] = a ? T(1) : T(0);
    cnt += allowed[j];
  }
  return cnt;
}

// 1.5-entmax on r0 = max((x - max) / 2 + 1, 0), in place: r0 becomes r = max(x - tau, 0).
// The reference's sort-free search (_entmax.py: closed forms alternating around the threshold,
// Newton's step where a closed form has no root), then the sort-based algorithm for a row
// still open after kEntmaxMaxEvals evaluations.
template <typename T>
void entmax_row(T* r0, T* r, int64_t n) {
  auto stats = [&](T d, T& c, T& s1, T& s2) {
    c = 0; s1 = 0; s2 = 0;
    for (int64_t j = 0; j < n; ++j) {
      const T v = std::max(r0[j] - d, T(0));
      r[j] = v;
      c += v > 0 ? T(1) : T(0);
      s1 += v;
      s2 += v * v;
    }
  };
  T d = 0, c, s1, s2;
  stats(d, c, s1, s2);
  if (c <= 1) return;
  int evals = 1;
  while (evals < kEntmaxMaxEvals) {
    const T q = s2 - T(1);
    const T disc = s1 * s1 - c * q;
    const bool closed = disc >= 0;
    const bool lower = q >= 0;
    const T t = q / (std::sqrt(std::max(disc, T(0))) + s1);
    const T newton = (s2 - std::sqrt(s2)) / s1;
    d = d + (closed ? t : newton);
    T c_new;
    stats(d, c_new, s1, s2);
    ++evals;
    if (closed && (c_new == c || (c <= 2 && lower))) return;
    c = c_new;
  }
  // Sort-based (Peters et al.) on x = r0 - 1, as _entmax15_sorted.
  std::vector<T> xs(r0, r0 + n);
  for (auto& v : xs) v -= T(1);
  std::sort(xs.begin(), xs.end(), [](T a, T b) { return a > b; });
  T csum = 0, csq = 0, tau = 0;
  int64_t support = 0;
  std::vector<T> taus(n);
  for (int64_t k = 0; k < n; ++k) {
    csum += xs[k];
    csq += xs[k] * xs[k];
    const T kk = T(k + 1);
    const T mean = csum / kk;
    const T ss = csq - csum * mean;
    const T delta = std::max((T(1) - ss) / kk, T(0));
    taus[k] = mean - std::sqrt(delta);
    if (taus[k] <= xs[k]) support = k + 1;
  }
  tau = taus[std::max<int64_t>(support, 1) - 1];
  for (int64_t j = 0; j < n; ++j) r[j] = std::max(r0[j] - T(1) - tau, T(0));
}

template <typename T>
void forward_impl(const T* logits, const bool* present, const T* gamma, T* weights, T* reg,
                  int64_t M, int64_t H, int64_t N, T sqrt_d, int64_t kind, bool want_reg,
                  std::atomic<int>& bad) {
  const int64_t rows = M * H * N;
  const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(N, 1));
  at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(3 * N);
    T* allowed = buf.data();
    T* x = allowed + N;
    T* tmp = x + N;
    const T neg_inf = -std::numeric_limits<T>::infinity();
    for (int64_t row = begin; row < end; ++row) {
      const int64_t m = row / (H * N);
      const int64_t h = (row / N) % H;
      const T* z = logits + row * N;
      T* p = weights + row * N;
      RowCtx<T> ctx{N, present ? present + m * N : nullptr, row % N};
      const T n_allowed = fill_allowed(ctx, allowed);
      if (want_reg) {
        T acc = 0;
        for (int64_t j = 0; j < N; ++j) acc += allowed[j] > 0 ? z[j] * z[j] : T(0);
        reg[row] = acc / std::max(n_allowed, T(1));
      }
      // scaled scores, -inf where not allowed (and where the logit itself is -inf)
      T mx = neg_inf;
      int flags = 0;
      for (int64_t j = 0; j < N; ++j) {
        const T v = allowed[j] > 0 ? z[j] / sqrt_d : neg_inf;
        x[j] = v;
        mx = std::max(mx, v);
        flags |= (v != v) ? 1 : 0;
        flags |= (v == -neg_inf) ? 2 : 0;
      }
      if (flags) {
        bad.fetch_or(flags);
        for (int64_t j = 0; j < N; ++j) p[j] = 0;
        continue;
      }
      if (mx == neg_inf) {  // nothing attendable: zeros
        for (int64_t j = 0; j < N; ++j) p[j] = 0;
        continue;
      }
      if (kind == kSoftmax) {
        T s = 0;
        for (int64_t j = 0; j < N; ++j) {
          const T e = fast_exp(x[j] - mx);
          p[j] = e;
          s += e;
        }
        const T inv = T(1) / s;
        for (int64_t j = 0; j < N; ++j) p[j] *= inv;
      } else if (kind == kSparsemax) {
        const T g = gamma[h];
        for (int64_t j = 0; j < N; ++j) x[j] = (x[j] - mx) / g;  // top entry at exactly 0
        // Michelot's iteration from tau = -1 (a lower bound: the top entry alone has mass
        // 0 - tau <= 1); each closed form on the current support is a lower bound again and
        // the supports shrink, so an unchanged support size ends it, exactly.
        T tau = -1, c = 0, s = 0;
        for (int64_t j = 0; j < N; ++j) {
          const bool in = x[j] > tau;
          c += in ? T(1) : T(0);
          s += in ? x[j] : T(0);
        }
        for (int64_t it = 0; it <= N; ++it) {
          const T t = (s - T(1)) / c;
          T c2 = 0, s2 = 0;
          for (int64_t j = 0; j < N; ++j) {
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
        for (int64_t j = 0; j < N; ++j) x[j] = std::max((x[j] - mx) * T(0.5) + T(1), T(0));
        entmax_row(x, tmp, N);
        for (int64_t j = 0; j < N; ++j) p[j] = tmp[j] * tmp[j];
      }
    }
  });
}

template <typename T>
void backward_impl(const T* logits, const T* weights, const T* grad_w, const T* grad_reg,
                   const bool* present, const T* gamma, T* grad_z, T* grad_gamma_rows,
                   int64_t M, int64_t H, int64_t N, T sqrt_d, int64_t kind) {
  const int64_t rows = M * H * N;
  const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(N, 1));
  at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
    std::vector<T> buf(N);
    T* allowed = buf.data();
    for (int64_t row = begin; row < end; ++row) {
      const int64_t m = row / (H * N);
      const int64_t h = (row / N) % H;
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
        RowCtx<T> ctx{N, present ? present + m * N : nullptr, row % N};
        const T n_allowed = fill_allowed(ctx, allowed);
        const T coef = T(2) * grad_reg[row] / std::max(n_allowed, T(1));
        for (int64_t j = 0; j < N; ++j) dz[j] += allowed[j] > 0 ? coef * z[j] : T(0);
      }
    }
  });
}

void check_inputs(const torch::Tensor& logits, const c10::optional<torch::Tensor>& present,
                  const c10::optional<torch::Tensor>& gamma) {
  TORCH_CHECK(logits.dim() == 4 && logits.size(2) == logits.size(3),
              "attention_chain: logits must be [M, H, N, N]");
  TORCH_CHECK(logits.is_contiguous(), "attention_chain: logits must be contiguous");
  TORCH_CHECK(logits.device().is_cpu(), "attention_chain: a CPU tensor is expected");
  TORCH_CHECK(logits.scalar_type() == at::kFloat || logits.scalar_type() == at::kDouble,
              "attention_chain: float32 or float64 logits are expected");
  if (present.has_value()) {
    const auto& p = *present;
    TORCH_CHECK(p.scalar_type() == at::kBool && p.is_contiguous() && p.dim() == 2 &&
                    p.size(0) == logits.size(0) && p.size(1) == logits.size(3),
                "attention_chain: present must be a contiguous bool [M, N]");
  }
  if (gamma.has_value()) {
    TORCH_CHECK(gamma->dim() == 1 && gamma->size(0) == logits.size(1) &&
                    gamma->scalar_type() == logits.scalar_type() && gamma->is_contiguous(),
                "attention_chain: gamma must be [H] of the logits' dtype");
  }
}

}  // namespace

// Returns (weights [M, H, N, N], reg [M, H, N], flags): flags 1 = NaN, 2 = +inf in an allowed
// entry (the caller raises).
std::vector<torch::Tensor> chain_forward(torch::Tensor logits, c10::optional<torch::Tensor> present,
                                         c10::optional<torch::Tensor> gamma, double sqrt_d,
                                         int64_t kind, bool want_reg) {
  check_inputs(logits, present, gamma);
  TORCH_CHECK(kind != kSparsemax || gamma.has_value(), "attention_chain: sparsemax needs gamma");
  const int64_t M = logits.size(0), H = logits.size(1), N = logits.size(2);
  auto weights = torch::empty_like(logits);
  auto reg = want_reg ? torch::empty({M, H, N}, logits.options()) : torch::Tensor();
  std::atomic<int> bad{0};
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "chain_forward", [&] {
    forward_impl<scalar_t>(logits.data_ptr<scalar_t>(),
                           present.has_value() ? present->data_ptr<bool>() : nullptr,
                           gamma.has_value() ? gamma->data_ptr<scalar_t>() : nullptr,
                           weights.data_ptr<scalar_t>(), want_reg ? reg.data_ptr<scalar_t>() : nullptr,
                           M, H, N, static_cast<scalar_t>(sqrt_d), kind, want_reg, bad);
  });
  auto flags = torch::full({1}, static_cast<int64_t>(bad.load()), torch::kLong);
  return {weights, reg, flags};
}

// Returns (grad_logits [M, H, N, N], grad_gamma per row [M, H, N] or undefined).
std::vector<torch::Tensor> chain_backward(torch::Tensor logits, torch::Tensor weights,
                                          torch::Tensor grad_w,
                                          c10::optional<torch::Tensor> grad_reg,
                                          c10::optional<torch::Tensor> present,
                                          c10::optional<torch::Tensor> gamma, double sqrt_d,
                                          int64_t kind, bool want_gamma_grad) {
  check_inputs(logits, present, gamma);
  TORCH_CHECK(weights.is_contiguous() && grad_w.is_contiguous(),
              "attention_chain: contiguous weights and gradients are expected");
  const int64_t M = logits.size(0), H = logits.size(1), N = logits.size(2);
  auto grad_z = torch::empty_like(logits);
  torch::Tensor ggam;
  if (want_gamma_grad) ggam = torch::empty({M, H, N}, logits.options());
  torch::Tensor greg;
  if (grad_reg.has_value()) greg = grad_reg->contiguous();
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "chain_backward", [&] {
    backward_impl<scalar_t>(logits.data_ptr<scalar_t>(), weights.data_ptr<scalar_t>(),
                            grad_w.data_ptr<scalar_t>(),
                            greg.defined() ? greg.data_ptr<scalar_t>() : nullptr,
                            present.has_value() ? present->data_ptr<bool>() : nullptr,
                            gamma.has_value() ? gamma->data_ptr<scalar_t>() : nullptr,
                            grad_z.data_ptr<scalar_t>(),
                            want_gamma_grad ? ggam.data_ptr<scalar_t>() : nullptr, M, H, N,
                            static_cast<scalar_t>(sqrt_d), kind);
  });
  return {grad_z, ggam};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("chain_forward", &chain_forward, "fused attention chain, forward");
  m.def("chain_backward", &chain_backward, "fused attention chain, backward");
}
