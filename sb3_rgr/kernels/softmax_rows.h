#pragma once
#include <cmath>
#include <cstdint>

// The step both fused attentions share: weights w = softmax(scores) over the valid entries (zero on the
// others, all zero when none is valid, as sb3_rgr.modules.masked_softmax) and out = sum_k w[k] rows[k], the
// rows D long and `stride` apart. valid may be null (every entry valid).
template <typename T>
inline void softmax_aggregate(const T* scores, const bool* valid, int64_t n, const T* rows, int64_t stride, int64_t D,
                              T* w, T* __restrict__ out) {
  bool any = false;
  T best = 0;
  for (int64_t k = 0; k < n; ++k) {
    if (valid && !valid[k]) continue;
    if (!any || scores[k] > best) best = scores[k];
    any = true;
  }
  T total = 0;
  for (int64_t k = 0; k < n; ++k) {
    w[k] = (valid && !valid[k]) ? T(0) : std::exp(scores[k] - best);
    total += w[k];
  }
  const T inv = total > 0 ? T(1) / total : T(0);
  for (int64_t c = 0; c < D; ++c) out[c] = 0;
  for (int64_t k = 0; k < n; ++k) {
    w[k] *= inv;
    const T wk = w[k];
    if (wk == 0) continue;
    const T* __restrict__ row = rows + k * stride;
#pragma omp simd
    for (int64_t c = 0; c < D; ++c) out[c] += wk * row[c];
  }
}
