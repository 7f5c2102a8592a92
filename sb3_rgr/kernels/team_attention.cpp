#include <torch/extension.h>
#include <ATen/Parallel.h>

#include "softmax_rows.h"
#include <cmath>
#include <vector>

// One hop of the team attention of sb3_rgr.modules.TeamCommunication (one head), fused: per team b,
//   out[b] = ReLU(softmax_masked(q[b] k[b]^T * scale) v[b])
// with q, k, v side by side in qkv (B, N, 3D) and mask (B, N, N) bool, or empty when every entry is valid.
// A row with no valid entry gets zero weights (as sb3_rgr.modules.masked_softmax). The teams are tiny
// (N agents, D features), so PyTorch runs this as ~25 small kernels per hop, forward and backward; here it is
// one loop over the teams each way.

template <typename T>
void forward_kernel(const T* qkv, const bool* mask, T* out, T* attn, int64_t B, int64_t N, int64_t D, T scale) {
  const int64_t row = 3 * D;
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<T> s(N);
    for (int64_t b = b0; b < b1; ++b) {
      const T* base = qkv + b * N * row;
      for (int64_t i = 0; i < N; ++i) {
        const T* q = base + i * row;
        const bool* valid = mask ? mask + (b * N + i) * N : nullptr;
        for (int64_t j = 0; j < N; ++j) {
          if (valid && !valid[j]) continue;
          const T* k = base + j * row + D;
          T acc = 0;
#pragma omp simd reduction(+ : acc)
          for (int64_t c = 0; c < D; ++c) acc += q[c] * k[c];
          s[j] = acc * scale;
        }
        T* __restrict__ o = out + (b * N + i) * D;
        softmax_aggregate(s.data(), valid, N, base + 2 * D, row, D, attn + (b * N + i) * N, o);
        for (int64_t c = 0; c < D; ++c) o[c] = o[c] > 0 ? o[c] : T(0);
      }
    }
  });
}

template <typename T>
void backward_kernel(const T* grad, const T* qkv, const T* attn, const T* out, T* dqkv, int64_t B, int64_t N,
                     int64_t D, T scale) {
  const int64_t row = 3 * D;
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<T> g(N * D), da(N);
    for (int64_t b = b0; b < b1; ++b) {
      const T* base = qkv + b * N * row;
      T* dbase = dqkv + b * N * row;
      for (int64_t x = 0; x < N * row; ++x) dbase[x] = 0;
      for (int64_t x = 0; x < N * D; ++x) {
        const int64_t at = b * N * D + x;
        g[x] = out[at] > 0 ? grad[at] : T(0);
      }
      for (int64_t i = 0; i < N; ++i) {
        const T* a = attn + (b * N + i) * N;
        const T* __restrict__ gi = g.data() + i * D;
        T dot = 0;
        for (int64_t j = 0; j < N; ++j) {
          const T* __restrict__ v = base + j * row + 2 * D;
          T* __restrict__ dv = dbase + j * row + 2 * D;
          T acc = 0;
          const T w = a[j];
#pragma omp simd reduction(+ : acc)
          for (int64_t c = 0; c < D; ++c) {
            acc += gi[c] * v[c];
            dv[c] += w * gi[c];
          }
          da[j] = acc;
          dot += a[j] * acc;
        }
        const T* __restrict__ q = base + i * row;
        T* __restrict__ dq = dbase + i * row;
        for (int64_t j = 0; j < N; ++j) {
          const T ds = a[j] * (da[j] - dot) * scale;
          if (ds == 0) continue;
          const T* __restrict__ k = base + j * row + D;
          T* __restrict__ dk = dbase + j * row + D;
#pragma omp simd
          for (int64_t c = 0; c < D; ++c) {
            dq[c] += ds * k[c];
            dk[c] += ds * q[c];
          }
        }
      }
    }
  });
}

std::vector<at::Tensor> team_attention_forward(at::Tensor qkv, at::Tensor mask, double scale) {
  TORCH_CHECK(qkv.dim() == 3 && qkv.size(2) % 3 == 0, "qkv must be (B, N, 3D)");
  qkv = qkv.contiguous();
  const int64_t B = qkv.size(0), N = qkv.size(1), D = qkv.size(2) / 3;
  const bool* m = nullptr;
  if (mask.defined() && mask.numel() > 0) {
    TORCH_CHECK(mask.scalar_type() == at::kBool && mask.sizes() == at::IntArrayRef({B, N, N}), "mask must be bool (B, N, N)");
    mask = mask.contiguous();
    m = mask.data_ptr<bool>();
  }
  auto out = at::empty({B, N, D}, qkv.options());
  auto attn = at::empty({B, N, N}, qkv.options());
  AT_DISPATCH_FLOATING_TYPES(qkv.scalar_type(), "team_attention_forward", [&] {
    forward_kernel<scalar_t>(qkv.data_ptr<scalar_t>(), m, out.data_ptr<scalar_t>(), attn.data_ptr<scalar_t>(), B, N, D,
                             static_cast<scalar_t>(scale));
  });
  return {out, attn};
}

at::Tensor team_attention_backward(at::Tensor grad, at::Tensor qkv, at::Tensor attn, at::Tensor out, double scale) {
  grad = grad.contiguous();
  const int64_t B = qkv.size(0), N = qkv.size(1), D = qkv.size(2) / 3;
  auto dqkv = at::empty_like(qkv);
  AT_DISPATCH_FLOATING_TYPES(qkv.scalar_type(), "team_attention_backward", [&] {
    backward_kernel<scalar_t>(grad.data_ptr<scalar_t>(), qkv.data_ptr<scalar_t>(), attn.data_ptr<scalar_t>(),
                              out.data_ptr<scalar_t>(), dqkv.data_ptr<scalar_t>(), B, N, D, static_cast<scalar_t>(scale));
  });
  return dqkv;
}
