#include <torch/extension.h>
#include <ATen/Parallel.h>

#include "softmax_rows.h"
#include <cmath>
#include <mutex>
#include <vector>

// The GAT attention of sb3_rgr.modules.OpponentGraphReasoning, fused: for every row r and target j (the
// last T of the S sources),
//   e[r,j,k] = LeakyReLU(a_t . z[r,S-T+j] + a_s . z[r,k]),  w = softmax_k(e) over the present sources,
//   out[r,j] = sum_k w[r,j,k] z[r,k]
// with pair = [a_t; a_s] (2, D) and mask (R, S) bool, or empty when every source is present. A row with no
// present source gets zero weights. PyTorch runs this as ~20 small kernels forward and backward.

template <typename T>
void pair_forward_kernel(const T* z, const T* pair, const bool* mask, T* out, T* weights, T* scores, int64_t R,
                         int64_t S, int64_t NT, int64_t D, T slope) {
  const T* a_t = pair;
  const T* a_s = pair + D;
  at::parallel_for(0, R, 1, [&](int64_t r0, int64_t r1) {
    std::vector<T> src(S), lrelu(S);
    for (int64_t r = r0; r < r1; ++r) {
      const T* zr = z + r * S * D;
      const bool* present = mask ? mask + r * S : nullptr;
      for (int64_t k = 0; k < S; ++k) {
        const T* __restrict__ zk = zr + k * D;
        T acc = 0;
#pragma omp simd reduction(+ : acc)
        for (int64_t c = 0; c < D; ++c) acc += a_s[c] * zk[c];
        src[k] = acc;
      }
      for (int64_t j = 0; j < NT; ++j) {
        const T* __restrict__ zj = zr + (S - NT + j) * D;
        T target = 0;
#pragma omp simd reduction(+ : target)
        for (int64_t c = 0; c < D; ++c) target += a_t[c] * zj[c];
        T* e = scores + (r * NT + j) * S;
        for (int64_t k = 0; k < S; ++k) {
          e[k] = target + src[k];
          lrelu[k] = e[k] > 0 ? e[k] : slope * e[k];
        }
        softmax_aggregate(lrelu.data(), present, S, zr, D, D, weights + (r * NT + j) * S, out + (r * NT + j) * D);
      }
    }
  });
}

template <typename T>
void pair_backward_kernel(const T* grad, const T* z, const T* pair, const T* weights, const T* scores, T* dz, T* dpair,
                          int64_t R, int64_t S, int64_t NT, int64_t D, T slope) {
  const T* a_t = pair;
  const T* a_s = pair + D;
  std::mutex lock;
  for (int64_t c = 0; c < 2 * D; ++c) dpair[c] = 0;
  at::parallel_for(0, R, 1, [&](int64_t r0, int64_t r1) {
    std::vector<T> d_src(S), d_tgt(NT), dw(S), part(2 * D, T(0));
    for (int64_t r = r0; r < r1; ++r) {
      const T* zr = z + r * S * D;
      T* dzr = dz + r * S * D;
      for (int64_t x = 0; x < S * D; ++x) dzr[x] = 0;
      for (int64_t k = 0; k < S; ++k) d_src[k] = 0;
      for (int64_t j = 0; j < NT; ++j) {
        const T* __restrict__ g = grad + (r * NT + j) * D;
        const T* w = weights + (r * NT + j) * S;
        const T* e = scores + (r * NT + j) * S;
        T dot = 0;
        for (int64_t k = 0; k < S; ++k) {
          const T* __restrict__ zk = zr + k * D;
          T* __restrict__ dzk = dzr + k * D;
          const T wk = w[k];
          T acc = 0;
#pragma omp simd reduction(+ : acc)
          for (int64_t c = 0; c < D; ++c) {
            acc += g[c] * zk[c];
            dzk[c] += wk * g[c];
          }
          dw[k] = acc;
          dot += wk * acc;
        }
        T dt = 0;
        for (int64_t k = 0; k < S; ++k) {
          T de = w[k] * (dw[k] - dot);
          if (e[k] <= 0) de *= slope;
          d_src[k] += de;
          dt += de;
        }
        d_tgt[j] = dt;
      }
      for (int64_t k = 0; k < S; ++k) {
        const T ds = d_src[k];
        const T dt = k >= S - NT ? d_tgt[k - (S - NT)] : T(0);
        const T* __restrict__ zk = zr + k * D;
        T* __restrict__ dzk = dzr + k * D;
#pragma omp simd
        for (int64_t c = 0; c < D; ++c) {
          dzk[c] += ds * a_s[c] + dt * a_t[c];
          part[c] += dt * zk[c];
          part[D + c] += ds * zk[c];
        }
      }
    }
    std::lock_guard<std::mutex> guard(lock);
    for (int64_t c = 0; c < 2 * D; ++c) dpair[c] += part[c];
  });
}

std::vector<at::Tensor> pair_attention_forward(at::Tensor z, at::Tensor pair, at::Tensor mask, int64_t n_targets,
                                               double slope) {
  TORCH_CHECK(z.dim() == 3 && pair.dim() == 2 && pair.size(0) == 2 && pair.size(1) == z.size(2),
              "z must be (R, S, D) and pair (2, D)");
  z = z.contiguous();
  pair = pair.contiguous();
  const int64_t R = z.size(0), S = z.size(1), D = z.size(2);
  TORCH_CHECK(n_targets >= 0 && n_targets <= S, "n_targets must be in [0, S]");
  const bool* m = nullptr;
  if (mask.defined() && mask.numel() > 0) {
    TORCH_CHECK(mask.scalar_type() == at::kBool && mask.sizes() == at::IntArrayRef({R, S}), "mask must be bool (R, S)");
    mask = mask.contiguous();
    m = mask.data_ptr<bool>();
  }
  auto out = at::empty({R, n_targets, D}, z.options());
  auto weights = at::empty({R, n_targets, S}, z.options());
  auto scores = at::empty({R, n_targets, S}, z.options());
  AT_DISPATCH_FLOATING_TYPES(z.scalar_type(), "pair_attention_forward", [&] {
    pair_forward_kernel<scalar_t>(z.data_ptr<scalar_t>(), pair.data_ptr<scalar_t>(), m, out.data_ptr<scalar_t>(),
                                  weights.data_ptr<scalar_t>(), scores.data_ptr<scalar_t>(), R, S, n_targets, D,
                                  static_cast<scalar_t>(slope));
  });
  return {out, weights, scores};
}

std::vector<at::Tensor> pair_attention_backward(at::Tensor grad, at::Tensor z, at::Tensor pair, at::Tensor weights,
                                                at::Tensor scores, double slope) {
  grad = grad.contiguous();
  const int64_t R = z.size(0), S = z.size(1), D = z.size(2), NT = weights.size(1);
  auto dz = at::empty_like(z);
  auto dpair = at::empty_like(pair);
  AT_DISPATCH_FLOATING_TYPES(z.scalar_type(), "pair_attention_backward", [&] {
    pair_backward_kernel<scalar_t>(grad.data_ptr<scalar_t>(), z.data_ptr<scalar_t>(), pair.data_ptr<scalar_t>(),
                                   weights.data_ptr<scalar_t>(), scores.data_ptr<scalar_t>(), dz.data_ptr<scalar_t>(),
                                   dpair.data_ptr<scalar_t>(), R, S, NT, D, static_cast<scalar_t>(slope));
  });
  return {dz, dpair};
}
