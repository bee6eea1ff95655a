// The sort-based 1.5-entmax threshold of Peters et al. for one row: the fallback for a row
// whose sort-free search (block_forward.h) is still open after kEntmaxMaxEvals evaluations
// (none in the tests; a tie at the threshold could in principle keep one alternating).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>

namespace chain {

// For r0 = max((x - max) / 2 + 1, 0) (n entries, copied into `sorted`, n entries of scratch):
// the shift d with sum(max(r0 - d, 0)^2) = 1.  Over the top k entries of xs = r0 - 1 sorted
// in decreasing order, tau_k = mean - sqrt((1 - (sum of squares - k mean^2)) / k); the support
// is the largest k with tau_k <= xs[k-1], and d = 1 + tau_k there.
template <typename T>
T entmax_sorted_shift(const T* r0, int64_t n, T* sorted) {
  for (int64_t j = 0; j < n; ++j) sorted[j] = r0[j] - T(1);
  std::sort(sorted, sorted + n, std::greater<T>());
  T sum = 0, squares = 0, tau = 0;
  for (int64_t k = 0; k < n; ++k) {
    sum += sorted[k];
    squares += sorted[k] * sorted[k];
    const T count = T(k + 1);
    const T mean = sum / count;
    const T spread = std::max((T(1) - (squares - sum * mean)) / count, T(0));
    const T tau_k = mean - std::sqrt(spread);
    if (k == 0 || tau_k <= sorted[k]) tau = tau_k;
  }
  return T(1) + tau;
}

}  // namespace chain
