// The attention chain of MAAC's critic fused on CPU, a vector register's lanes of rows at a
// time: the torch bindings of the block kernels in block_forward.h, block_backward.h and
// row_backward.h, and of the small-N products in agent_products.h (see ../_cpp.py, which
// compiles this file on first use).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/python.h>

#include <algorithm>
#include <atomic>
#include <vector>

#include "agent_products.h"
#include "block_backward.h"
#include "block_forward.h"
#include "row_backward.h"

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

// Blocks of kLanes<T> rows per task: about 16384 entries.
template <typename T>
int64_t grain_blocks(int64_t n) {
  return std::max<int64_t>(1, 16384 / (chain::kLanes<T> * std::max<int64_t>(n, 1)));
}

// One task's scratch: the tiles of a block (3 of N lane vectors), the staging rows of a short
// block, and a row's worth of entries twice (the entmax fallback's column and sort).
template <typename T>
struct BlockScratch {
  explicit BlockScratch(int64_t n)
      : tiles(3 * n), staging(chain::kLanes<T> * n), column(n), sorted(n) {}
  std::vector<chain::Vec<T>> tiles;
  std::vector<T> staging, column, sorted;
};

// fn(scratch, row0, rows) over the blocks of kLanes<T> rows of [0, n_rows) (the last one may be
// shorter), in parallel; returns the OR of what the calls return.
template <typename T, typename Fn>
int for_each_block(int64_t n_rows, int64_t n, const Fn& fn) {
  std::atomic<int> out{0};
  constexpr int L = chain::kLanes<T>;
  const int64_t blocks = (n_rows + L - 1) / L;
  at::parallel_for(0, blocks, grain_blocks<T>(n), [&](int64_t begin, int64_t end) {
    BlockScratch<T> scratch(n);
    int acc = 0;
    for (int64_t b = begin; b < end; ++b) {
      const int64_t row0 = b * L;
      acc |= fn(scratch, row0, static_cast<int>(std::min<int64_t>(L, n_rows - row0)));
    }
    if (acc) out.fetch_or(acc);
  });
  return out.load();
}

}  // namespace

// (weights [M, H, Q, N], reg [M, H, Q], flags [1]): flags 1 = NaN, 2 = +inf among the allowed
// scores (the caller raises).  entmax_evals: the evaluations of 1.5-entmax's sort-free search
// before the sort takes over (fewer only in tests, to run the sort).
std::vector<at::Tensor> chain_forward(at::Tensor logits, c10::optional<at::Tensor> present,
                                      c10::optional<at::Tensor> gamma, double sqrt_d,
                                      int64_t kind, bool want_reg, bool self_mask,
                                      int64_t entmax_evals) {
  check_inputs(logits, present, gamma);
  self_mask_ok(logits, self_mask);
  TORCH_CHECK(kind != chain::kSparsemax || gamma.has_value(),
              "attention_chain: sparsemax needs gamma");
  TORCH_CHECK(entmax_evals >= 1, "attention_chain: entmax_evals must be at least 1");
  const int64_t M = logits.size(0), H = logits.size(1), Q = logits.size(2), N = logits.size(3);
  auto weights = at::empty_like(logits);
  auto reg = want_reg ? at::empty({M, H, Q}, logits.options()) : at::Tensor();
  int bad = 0;
  AT_DISPATCH_FLOATING_TYPES(logits.scalar_type(), "chain_forward", [&] {
    const scalar_t* z = logits.data_ptr<scalar_t>();
    const bool* pres = present.has_value() ? present->data_ptr<bool>() : nullptr;
    const scalar_t* g = gamma.has_value() ? gamma->data_ptr<scalar_t>() : nullptr;
    scalar_t* w = weights.data_ptr<scalar_t>();
    scalar_t* r = want_reg ? reg.data_ptr<scalar_t>() : nullptr;
    const chain::ChainLayout layout{H, Q, N, self_mask};
    const scalar_t sd = static_cast<scalar_t>(sqrt_d);
    const int evals = static_cast<int>(std::min<int64_t>(entmax_evals, chain::kEntmaxMaxEvals));
    bad = for_each_block<scalar_t>(
        M * H * Q, N, [&](BlockScratch<scalar_t>& sc, int64_t row0, int rows) {
          return chain::forward_block<scalar_t>(layout, row0, rows, z, pres, g, sd, kind, evals,
                                                w, r, sc.tiles.data(), sc.staging.data(),
                                                sc.column.data(), sc.sorted.data());
        });
  });
  auto flags = at::full({1}, static_cast<int64_t>(bad), at::kLong);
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
    const chain::ChainLayout layout{H, Q, N, self_mask};
    const scalar_t sd = static_cast<scalar_t>(sqrt_d);
    for_each_block<scalar_t>(M * H * Q, N, [&](BlockScratch<scalar_t>& sc, int64_t row0, int rows) {
      if (N >= chain::kLanes<scalar_t>)
        chain::backward_rows<scalar_t>(layout, row0, rows, z, p, gw, gr, pres, g, sd, kind, dz,
                                       dg, sc.column.data());
      else
        chain::backward_block<scalar_t>(layout, row0, rows, z, p, gw, gr, pres, g, sd, kind, dz,
                                        dg, sc.tiles.data(), sc.staging.data());
      return 0;
    });
  });
  return {grad_z, ggam};
}

namespace {

void check_agent_major(const at::Tensor& t, const char* what) {
  TORCH_CHECK(t.dim() == 3 && t.is_contiguous() && t.device().is_cpu() &&
                  (t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble),
              "agent_products: ", what, " must be a contiguous float32/float64 CPU [N, M, C]");
}

// (m, h) pairs per task: about 16384 multiply-adds each.
int64_t grain_mh(int64_t n_a, int64_t n_b, int64_t dh) {
  return std::max<int64_t>(1, 16384 / std::max<int64_t>(1, n_a * n_b * dh));
}

}  // namespace

// [M, H, N_a, N_b] of the per-head dot products of a [N_a, M, H * dh] and b [N_b, M, H * dh].
at::Tensor pair_dots(at::Tensor a, at::Tensor b, int64_t heads) {
  check_agent_major(a, "a");
  check_agent_major(b, "b");
  TORCH_CHECK(a.scalar_type() == b.scalar_type() && a.size(1) == b.size(1) &&
                  a.size(2) == b.size(2) && heads >= 1 && a.size(2) % heads == 0,
              "pair_dots: a and b must share M, C (a multiple of heads) and dtype");
  const int64_t n_a = a.size(0), n_b = b.size(0), M = a.size(1), C = a.size(2);
  const int64_t dh = C / heads;
  auto out = at::empty({M, heads, n_a, n_b}, a.options());
  AT_DISPATCH_FLOATING_TYPES(a.scalar_type(), "pair_dots", [&] {
    const scalar_t* pa = a.data_ptr<scalar_t>();
    const scalar_t* pb = b.data_ptr<scalar_t>();
    scalar_t* po = out.data_ptr<scalar_t>();
    at::parallel_for(0, M * heads, grain_mh(n_a, n_b, dh), [&](int64_t begin, int64_t end) {
      for (int64_t mh = begin; mh < end; ++mh) {
        const int64_t m = mh / heads, h = mh % heads;
        const int64_t at_ = m * C + h * dh;
        chain::pair_dots_mh<scalar_t>(pa + at_, pb + at_, n_a, n_b, M * C, dh,
                                      po + mh * n_a * n_b);
      }
    });
  });
  return out;
}

// [N_out, M, H * dh]: per head, w [M, H, N_out, N_in] (transpose: [M, H, N_in, N_out], read as
// its transpose) times x [N_in, M, H * dh].
at::Tensor weighted_sum(at::Tensor w, at::Tensor x, bool transpose) {
  check_agent_major(x, "x");
  TORCH_CHECK(w.dim() == 4 && w.is_contiguous() && w.scalar_type() == x.scalar_type() &&
                  w.size(0) == x.size(1) && x.size(2) % w.size(1) == 0 &&
                  w.size(transpose ? 2 : 3) == x.size(0),
              "weighted_sum: w must be a contiguous [M, H, N_out, N_in] matching x [N_in, M, C]");
  const int64_t M = x.size(1), C = x.size(2), heads = w.size(1), n_in = x.size(0);
  const int64_t n_out = w.size(transpose ? 3 : 2), dh = C / heads;
  auto out = at::empty({n_out, M, C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "weighted_sum", [&] {
    const scalar_t* pw = w.data_ptr<scalar_t>();
    const scalar_t* px = x.data_ptr<scalar_t>();
    scalar_t* po = out.data_ptr<scalar_t>();
    at::parallel_for(0, M * heads, grain_mh(n_out, n_in, dh), [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> acc(transpose ? n_out * dh : 0);
      for (int64_t mh = begin; mh < end; ++mh) {
        const int64_t m = mh / heads, h = mh % heads;
        const int64_t at_ = m * C + h * dh;
        if (transpose)
          chain::weighted_sum_t_mh<scalar_t>(pw + mh * n_out * n_in, px + at_, n_in, n_out,
                                             M * C, dh, po + at_, acc.data());
        else
          chain::weighted_sum_mh<scalar_t>(pw + mh * n_out * n_in, px + at_, n_out, n_in, M * C,
                                           dh, po + at_);
      }
    });
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("chain_forward", &chain_forward, "fused attention chain, forward", pybind11::arg("logits"),
        pybind11::arg("present"), pybind11::arg("gamma"), pybind11::arg("sqrt_d"),
        pybind11::arg("kind"), pybind11::arg("want_reg"), pybind11::arg("self_mask"),
        pybind11::arg("entmax_evals") = static_cast<int64_t>(chain::kEntmaxMaxEvals));
  m.def("chain_backward", &chain_backward, "fused attention chain, backward");
  m.def("pair_dots", &pair_dots, "per-head dot products of agent-major rows");
  m.def("weighted_sum", &weighted_sum, "per-head weighted sums of agent-major rows");
}
