// Which keys each row of a block may attend, and its head's γ: the per-lane bookkeeping that
// the forward and the backward of a block share.
//
// Row `row` of the [M, H, Q, N] logits is sample m = row / (H Q), head h = (row / Q) % H,
// query agent row % Q; with the self mask it may not attend key row % Q, and never a key
// absent from its sample (present[m * N + j] false).
#pragma once

#include <cstdint>

#include "lanes.h"

namespace chain {

// The attention chain's shape and options, as the bindings receive them.
struct ChainLayout {
  int64_t heads;    // H
  int64_t queries;  // Q
  int64_t keys;     // N, the row length
  bool self_mask;   // row i of each [Q, N] block may not attend key i
};

template <typename T>
struct BlockLanes {
  int rows;                        // the block's rows: lanes 0..rows-1, the others idle
  Mask<T> active;                  // lanes < rows
  Mask<T> self;                    // the key each lane may not attend (-1: none)
  const bool* present[kLanes<T>];  // each lane's sample's presence row (null: all present)
  bool any_present;                // whether present rows are used at all
  bool one_sample;                 // whether all lanes are rows of one sample
  Vec<T> inv_gamma;                // 1 / the lane's head's γ (1 without γ)
  Vec<T> gamma;                    // the lane's head's γ (1 without γ)

  // The lanes allowed to attend key j (a Mask lane-wise).
  Mask<T> allowed(int64_t j) const {
    Mask<T> m = active & (self != static_cast<Index<T>>(j));
    if (!any_present) return m;
    if (one_sample) return present[0][j] ? m : Mask<T>{};  // most blocks: one row to read
    Mask<T> p;
    for (int l = 0; l < kLanes<T>; ++l) p[l] = present[l][j] ? -1 : 0;
    return m & p;
  }
};

// The lanes of the block of `rows` rows from row0 (present: [M, N] or null, gamma: [H] or
// null).
template <typename T>
BlockLanes<T> block_lanes(const ChainLayout& layout, int64_t row0, int rows,
                          const bool* present, const T* gamma) {
  BlockLanes<T> b;
  b.rows = rows;
  b.any_present = present != nullptr;
  // Sample, head and query of row0, then stepped lane by lane (no division per lane).
  int64_t query = row0 % layout.queries, rest = row0 / layout.queries;
  int64_t head = rest % layout.heads, sample = rest / layout.heads;
  for (int l = 0; l < kLanes<T>; ++l) {
    // Idle lanes keep the last row's bookkeeping: valid memory, masked out by `active`.
    b.active[l] = l < rows ? -1 : 0;
    b.self[l] = layout.self_mask ? query : -1;
    b.present[l] = present != nullptr ? present + sample * layout.keys : nullptr;
    b.gamma[l] = gamma != nullptr ? gamma[head] : T(1);
    if (l + 1 < rows && ++query == layout.queries) {
      query = 0;
      if (++head == layout.heads) head = 0, ++sample;
    }
  }
  b.one_sample = b.present[0] == b.present[kLanes<T> - 1];  // consecutive rows: all between
  b.inv_gamma = splat<T>(1) / b.gamma;  // one vector division, not one per lane
  return b;
}

}  // namespace chain
