// Fused Gaussian log-density per row and its gradient on the CPU. Rows are cut into fixed-size
// chunks (independent of the thread count), each summed with 16 fp32 lanes, and the chunk partials
// are added in chunk order: the result is bitwise the same for any number of threads. No
// (x - mean)^2 tensor is formed, forward or backward.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <vector>

#include "../checks.h"

namespace rlwg {
namespace {

constexpr int64_t kChunk = 1 << 14;
constexpr int kLanes = 16;

template <typename scalar_t, typename T>
T chunk_sum_sq(const scalar_t* x, const scalar_t* m, int64_t n) {
  T acc[kLanes] = {};
  int64_t e = 0;
  for (; e + kLanes <= n; e += kLanes) {
    for (int l = 0; l < kLanes; ++l) {
      const T d = static_cast<T>(x[e + l]) - static_cast<T>(m[e + l]);
      acc[l] += d * d;
    }
  }
  for (int l = 0; e < n; ++e, ++l) {
    const T d = static_cast<T>(x[e]) - static_cast<T>(m[e]);
    acc[l] += d * d;
  }
  for (int w = kLanes / 2; w > 0; w /= 2) {
    for (int l = 0; l < w; ++l) acc[l] += acc[l + w];
  }
  return acc[0];
}

std::tuple<at::Tensor, at::Tensor> gaussian_logprob_cpu(const at::Tensor& x_, const at::Tensor& mean_,
                                                        const at::Tensor& std_, bool average) {
  check_logprob_args(x_, mean_, std_);
  const at::Tensor x = x_.contiguous(), mean = mean_.contiguous(), sd = std_.contiguous();
  const int64_t B = x.size(0);
  const int64_t M = B > 0 ? x.numel() / B : 0;
  at::Tensor logp = at::empty({B}, sd.options());  // (B,)
  at::Tensor sq = at::empty({B}, sd.options());    // (B,)
  const int64_t chunks = std::max<int64_t>(1, (M + kChunk - 1) / kChunk);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "gaussian_logprob_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const scalar_t* px = x.const_data_ptr<scalar_t>();
    const scalar_t* pm = mean.const_data_ptr<scalar_t>();
    std::vector<T> partial(B * chunks);
    at::parallel_for(0, B * chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t c = begin; c < end; ++c) {
        const int64_t b = c / chunks, lo = (c % chunks) * kChunk, hi = std::min(M, lo + kChunk);
        partial[c] = lo < hi ? chunk_sum_sq<scalar_t, T>(px + b * M + lo, pm + b * M + lo, hi - lo) : T(0);
      }
    });
    const T* ps = sd.const_data_ptr<T>();
    T* pl = logp.data_ptr<T>();
    T* pq = sq.data_ptr<T>();
    for (int64_t b = 0; b < B; ++b) {
      double s2 = 0.0;
      for (int64_t k = 0; k < chunks; ++k) s2 += partial[b * chunks + k];
      const double s = ps[b];
      const double lp = -s2 / (2.0 * s * s) - double(M) * (std::log(s) + kHalfLog2Pi);
      pl[b] = static_cast<T>(average ? lp / double(M) : lp);
      pq[b] = static_cast<T>(s2);
    }
  });
  return {logp, sq};
}

// The gradients of log p w.r.t. mean (d = (x - mean) / std^2, over M when averaged) and, when
// `with_x`, w.r.t. x (-d), written in one pass over x and mean. `sign` scales the first output
// (1: d log p / d mean, -1: d log p / d x). grad may be strided (autograd's expanded ones).
std::vector<at::Tensor> logprob_grads_cpu(const at::Tensor& grad_, const at::Tensor& x_, const at::Tensor& mean_,
                                          const at::Tensor& std_, bool average, double sign, bool with_x) {
  check_logprob_args(x_, mean_, std_);
  const int64_t B = x_.size(0);
  TORCH_CHECK(grad_.dim() == 1 && grad_.size(0) == B, "rlwg::gaussian_logprob_backward: grad must be (", B,
              ",), got ", grad_.sizes());
  const at::Tensor x = x_.contiguous(), mean = mean_.contiguous(), sd = std_.contiguous();
  const int64_t M = B > 0 ? x.numel() / B : 0;
  at::Tensor out = at::empty_like(x, at::MemoryFormat::Contiguous);                          // (B, ...)
  at::Tensor out_x = with_x ? at::empty_like(x, at::MemoryFormat::Contiguous) : at::Tensor();  // (B, ...)
  const at::Tensor grad = grad_.to(sd.scalar_type());  // (B,)
  const int64_t chunks = std::max<int64_t>(1, (M + kChunk - 1) / kChunk);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "gaussian_logprob_backward_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const scalar_t* px = x.const_data_ptr<scalar_t>();
    const scalar_t* pm = mean.const_data_ptr<scalar_t>();
    const T* pg = grad.const_data_ptr<T>();
    const int64_t sg = grad.stride(0);
    const T* ps = sd.const_data_ptr<T>();
    scalar_t* po = out.data_ptr<scalar_t>();
    scalar_t* pox = with_x ? out_x.data_ptr<scalar_t>() : nullptr;
    at::parallel_for(0, B * chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t c = begin; c < end; ++c) {
        const int64_t b = c / chunks, lo = b * M + (c % chunks) * kChunk, hi = std::min(b * M + M, lo + kChunk);
        const T k = T(sign) * pg[b * sg] / (ps[b] * ps[b] * (average ? T(M) : T(1)));
        if (pox == nullptr) {
          for (int64_t e = lo; e < hi; ++e) {
            po[e] = static_cast<scalar_t>(k * (static_cast<T>(px[e]) - static_cast<T>(pm[e])));
          }
        } else {
          for (int64_t e = lo; e < hi; ++e) {
            const T g = k * (static_cast<T>(px[e]) - static_cast<T>(pm[e]));
            po[e] = static_cast<scalar_t>(g);
            pox[e] = static_cast<scalar_t>(-g);
          }
        }
      }
    });
  });
  return with_x ? std::vector<at::Tensor>{out, out_x} : std::vector<at::Tensor>{out};
}

at::Tensor gaussian_logprob_backward_cpu(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& mean,
                                         const at::Tensor& std, bool average, double sign) {
  return logprob_grads_cpu(grad, x, mean, std, average, sign, false)[0];
}

std::tuple<at::Tensor, at::Tensor> gaussian_logprob_grads_cpu(const at::Tensor& grad, const at::Tensor& x,
                                                               const at::Tensor& mean, const at::Tensor& std,
                                                               bool average) {
  auto g = logprob_grads_cpu(grad, x, mean, std, average, 1.0, true);
  return {g[1], g[0]};
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CPU, m) {
  m.impl("gaussian_logprob", &gaussian_logprob_cpu);
  m.impl("gaussian_logprob_backward", &gaussian_logprob_backward_cpu);
  m.impl("gaussian_logprob_grads", &gaussian_logprob_grads_cpu);
}

}  // namespace rlwg
