// The attention chain of MAAC's critic fused row by row on CPU: the torch bindings of the row
// kernels in chain_kernels.h (see ../_cpp.py, which compiles this file on first use).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/python.h>

#include <algorithm>
#include <atomic>
#include <vector>

#include "chain_kernels.h"

namespace {

void check_inputs(const at::Tensor& logits, const c10::optional<at::Tensor>& present,
                  const c10::optional<at::Tensor>& gamma) {
  TORCH_CHECK(logits.dim() == 4, "attention_chain: logits must be [M, H, Q, N]");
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

bool self_mask_ok(const at::Tensor& logits, bool self_mask) {
  TORCH_CHECK(!self_mask || logits.size(2) == logits.size(3),
              "attention_chain: the self mask needs square [M, H, N, N] logits");
  return self_mask;
}

int64_t grain_rows(int64_t n) { return std::max<int64_t>(1, 16384 / std::max<int64_t>(n, 1)); }

}  // namespace

// (weights [M, H, Q, N], reg [M, H, Q], flags [1]): flags 1 = NaN, 2 = +inf among the allowed
// scores (the caller raises).
std::vector<at::Tensor> chain_forward(at::Tensor logits, c10::optional<at::Tensor> present,
                                      c10::optional<at::Tensor> gamma, double sqrt_d,
                                      int64_t kind, bool want_reg, bool self_mask) {
  check_inputs(logits, present, gamma);
  self_mask_ok(logits, self_mask);
  TORCH_CHECK(kind != chain::kSparsemax || gamma.has_value(),
              "attention_chain: sparsemax needs gamma");
  const int64_t M = logits.size(0), H = logits.size(1), Q = logits.size(2), N = logits.size(3);
  auto weights = at::empty_like(logits);
  auto reg = want_reg ? at::empty({M, H, Q}, logits.options()) : at::Tensor();
  std::atomic<int> bad{0};
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "chain_forward", [&] {
    const scalar_t* z = logits.data_ptr<scalar_t>();
    const bool* pres = present.has_value() ? present->data_ptr<bool>() : nullptr;
    const scalar_t* g = gamma.has_value() ? gamma->data_ptr<scalar_t>() : nullptr;
    scalar_t* w = weights.data_ptr<scalar_t>();
    scalar_t* r = want_reg ? reg.data_ptr<scalar_t>() : nullptr;
    at::parallel_for(0, M * H * Q, grain_rows(N), [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> scratch(3 * chain::padded(N));
      const int flags = chain::forward_rows<scalar_t>(begin, end, z, pres, g, w, r, H, Q, N,
                                                      self_mask, static_cast<scalar_t>(sqrt_d),
                                                      kind, scratch.data());
      if (flags) bad.fetch_or(flags);
    });
  });
  auto flags = at::full({1}, static_cast<int64_t>(bad.load()), at::kLong);
  return {weights, reg, flags};
}

// (grad_logits [M, H, Q, N], grad_gamma per row [M, H, Q] or undefined).
std::vector<at::Tensor> chain_backward(at::Tensor logits, at::Tensor weights, at::Tensor grad_w,
                                       c10::optional<at::Tensor> grad_reg,
                                       c10::optional<at::Tensor> present,
                                       c10::optional<at::Tensor> gamma, double sqrt_d,
                                       int64_t kind, bool want_gamma_grad, bool self_mask) {
  check_inputs(logits, present, gamma);
  self_mask_ok(logits, self_mask);
  TORCH_CHECK(weights.is_contiguous() && grad_w.is_contiguous() &&
                  weights.sizes() == logits.sizes() && grad_w.sizes() == logits.sizes(),
              "attention_chain: contiguous weights and gradients of the logits' shape expected");
  const int64_t M = logits.size(0), H = logits.size(1), Q = logits.size(2), N = logits.size(3);
  auto grad_z = at::empty_like(logits);
  at::Tensor ggam = want_gamma_grad ? at::empty({M, H, Q}, logits.options()) : at::Tensor();
  at::Tensor greg = grad_reg.has_value() ? grad_reg->contiguous() : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "chain_backward", [&] {
    const scalar_t* z = logits.data_ptr<scalar_t>();
    const scalar_t* p = weights.data_ptr<scalar_t>();
    const scalar_t* gw = grad_w.data_ptr<scalar_t>();
    const scalar_t* gr = greg.defined() ? greg.data_ptr<scalar_t>() : nullptr;
    const bool* pres = present.has_value() ? present->data_ptr<bool>() : nullptr;
    const scalar_t* g = gamma.has_value() ? gamma->data_ptr<scalar_t>() : nullptr;
    scalar_t* dz = grad_z.data_ptr<scalar_t>();
    scalar_t* dg = want_gamma_grad ? ggam.data_ptr<scalar_t>() : nullptr;
    at::parallel_for(0, M * H * Q, grain_rows(N), [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> scratch(N);
      chain::backward_rows<scalar_t>(begin, end, z, p, gw, gr, pres, g, dz, dg, H, Q, N,
                                     self_mask, static_cast<scalar_t>(sqrt_d), kind,
                                     scratch.data());
    });
  });
  return {grad_z, ggam};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("chain_forward", &chain_forward, "fused attention chain, forward");
  m.def("chain_backward", &chain_backward, "fused attention chain, backward");
}
