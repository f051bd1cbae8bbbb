// Fused Gaussian log-density per row and its gradient on the GPU. Forward: each block sums
// (x - mean)^2 over a fixed segment of one row (16-byte loads, fp32 lanes, fixed-order block
// reduction) into a partial; a second kernel adds a row's partials in order and applies the
// log-density formula. The segmentation depends only on the shape, so the result is deterministic,
// with no float atomics. Backward: one pass writing one or both gradients, 16-byte loads and stores.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <vector>

#include "../checks.h"
#include "common.cuh"

namespace rlwg {
namespace {

constexpr int kUnroll = 4;  // packets per thread per block segment

template <typename scalar_t, int V>
__global__ void __launch_bounds__(kThreads)
    sq_partial_kernel(const scalar_t* __restrict__ x, const scalar_t* __restrict__ m, int64_t B, int64_t M,
                      int64_t seg, at::opmath_type<scalar_t>* __restrict__ partial) {
  using T = at::opmath_type<scalar_t>;
  using P = Pack<scalar_t, V>;
  const int64_t lo = int64_t(blockIdx.x) * seg, hi = min(M, lo + seg);
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    const scalar_t* xr = x + b * M;
    const scalar_t* mr = m + b * M;
    T acc[V] = {};
    for (int64_t e = lo + int64_t(threadIdx.x) * V; e < hi; e += int64_t(kThreads) * V) {
      const P px = *reinterpret_cast<const P*>(xr + e);
      const P pm = *reinterpret_cast<const P*>(mr + e);
#pragma unroll
      for (int l = 0; l < V; ++l) {
        const T d = static_cast<T>(px.v[l]) - static_cast<T>(pm.v[l]);
        acc[l] += d * d;
      }
    }
    T total = T(0);
#pragma unroll
    for (int l = 0; l < V; ++l) total += acc[l];
    total = block_sum(total);
    if (threadIdx.x == 0) partial[b * gridDim.x + blockIdx.x] = total;
    __syncthreads();
  }
}

template <typename T>
__global__ void logprob_final_kernel(const T* __restrict__ partial, int64_t parts, const T* __restrict__ sd,
                                     int64_t M, bool average, T* __restrict__ logp, T* __restrict__ sq) {
  const int64_t b = blockIdx.x;
  T acc = T(0);
  for (int64_t k = threadIdx.x; k < parts; k += 32) acc += partial[b * parts + k];
  for (int o = 16; o > 0; o >>= 1) acc += __shfl_down_sync(0xffffffffu, acc, o);
  if (threadIdx.x == 0) {
    const T s = sd[b];
    const T lp = -acc / (T(2) * s * s) - T(M) * (log(s) + T(kHalfLog2Pi));
    logp[b] = average ? lp / T(M) : lp;
    sq[b] = acc;
  }
}

// out = sign * d log p / d mean and, when kWithX, out_x = -out (d log p / d x): one read of x and
// mean for both. grad is read through its stride (autograd passes expanded ones with stride 0).
template <typename scalar_t, int V, bool kWithX>
__global__ void __launch_bounds__(kThreads)
    logprob_backward_kernel(const at::opmath_type<scalar_t>* __restrict__ grad, int64_t grad_stride,
                            const at::opmath_type<scalar_t>* __restrict__ sd, const scalar_t* __restrict__ x,
                            const scalar_t* __restrict__ m, scalar_t* __restrict__ out, scalar_t* __restrict__ out_x,
                            int64_t B, int64_t M, bool average, at::opmath_type<scalar_t> sign) {
  using T = at::opmath_type<scalar_t>;
  using P = Pack<scalar_t, V>;
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    // d log p / d mean = (x - mean) / std^2, over M when averaged
    const T g = sign * grad[b * grad_stride] / (sd[b] * sd[b] * (average ? T(M) : T(1)));
    const int64_t row = b * M;
    for (int64_t e = (int64_t(blockIdx.x) * kThreads + threadIdx.x) * V; e < M; e += int64_t(gridDim.x) * kThreads * V) {
      const P px = *reinterpret_cast<const P*>(x + row + e);
      const P pm = *reinterpret_cast<const P*>(m + row + e);
      P po, pox;
#pragma unroll
      for (int l = 0; l < V; ++l) {
        const T d = g * (static_cast<T>(px.v[l]) - static_cast<T>(pm.v[l]));
        po.v[l] = static_cast<scalar_t>(d);
        if constexpr (kWithX) pox.v[l] = static_cast<scalar_t>(-d);
      }
      *reinterpret_cast<P*>(out + row + e) = po;
      if constexpr (kWithX) *reinterpret_cast<P*>(out_x + row + e) = pox;
    }
  }
}

bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

std::tuple<at::Tensor, at::Tensor> gaussian_logprob_cuda(const at::Tensor& x_, const at::Tensor& mean_,
                                                         const at::Tensor& std_, bool average) {
  check_logprob_args(x_, mean_, std_);
  const c10::cuda::CUDAGuard guard(x_.device());
  const at::Tensor x = x_.contiguous(), mean = mean_.contiguous(), sd = std_.contiguous();
  const int64_t B = x.size(0);
  const int64_t M = B > 0 ? x.numel() / B : 0;
  at::Tensor logp = at::empty({B}, sd.options());  // (B,)
  at::Tensor sq = at::empty({B}, sd.options());    // (B,)
  if (B == 0) return {logp, sq};
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "gaussian_logprob_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    constexpr int kV = 16 / sizeof(scalar_t);
    auto launch = [&](auto vec) {
      constexpr int V = decltype(vec)::value;
      const int64_t seg = kThreads * V * kUnroll;  // elements per block, fixed by the dtype alone
      const int64_t parts = std::max<int64_t>(1, ceil_div(M, seg));
      at::Tensor partial = at::empty({B, parts}, sd.options());  // (B, parts)
      const dim3 grid(unsigned(parts), unsigned(std::min<int64_t>(B, 65535)));
      sq_partial_kernel<scalar_t, V><<<grid, kThreads, 0, stream>>>(x.const_data_ptr<scalar_t>(),
                                                                     mean.const_data_ptr<scalar_t>(), B, M, seg,
                                                                     partial.data_ptr<T>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      logprob_final_kernel<T><<<unsigned(B), 32, 0, stream>>>(partial.const_data_ptr<T>(), parts,
                                                               sd.const_data_ptr<T>(), M, average,
                                                               logp.data_ptr<T>(), sq.data_ptr<T>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (M % kV == 0 && aligned16(x.const_data_ptr()) && aligned16(mean.const_data_ptr())) {
      launch(std::integral_constant<int, kV>{});
    } else {
      launch(std::integral_constant<int, 1>{});
    }
  });
  return {logp, sq};
}

// The gradient w.r.t. mean scaled by `sign` and, when `with_x`, the one w.r.t. x, in one pass.
std::vector<at::Tensor> logprob_grads_cuda(const at::Tensor& grad_, const at::Tensor& x_, const at::Tensor& mean_,
                                           const at::Tensor& std_, bool average, double sign, bool with_x) {
  check_logprob_args(x_, mean_, std_);
  const int64_t B = x_.size(0);
  TORCH_CHECK(grad_.dim() == 1 && grad_.size(0) == B, "rlwg::gaussian_logprob_backward: grad must be (", B,
              ",), got ", grad_.sizes());
  const c10::cuda::CUDAGuard guard(x_.device());
  const at::Tensor x = x_.contiguous(), mean = mean_.contiguous(), sd = std_.contiguous();
  const int64_t M = B > 0 ? x.numel() / B : 0;
  at::Tensor out = at::empty_like(x, at::MemoryFormat::Contiguous);                          // (B, ...)
  at::Tensor out_x = with_x ? at::empty_like(x, at::MemoryFormat::Contiguous) : at::Tensor();  // (B, ...)
  auto result = [&] { return with_x ? std::vector<at::Tensor>{out, out_x} : std::vector<at::Tensor>{out}; };
  if (B * M == 0) return result();
  const at::Tensor grad = grad_.to(sd.scalar_type());  // (B,), any stride
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "gaussian_logprob_backward_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    constexpr int kV = 16 / sizeof(scalar_t);
    auto launch = [&](auto vec, auto both) {
      constexpr int V = decltype(vec)::value;
      constexpr bool kBoth = decltype(both)::value;
      const int64_t blocks = std::min<int64_t>(ceil_div(M, int64_t(kThreads) * V), 65535);
      const dim3 grid(unsigned(blocks), unsigned(std::min<int64_t>(B, 65535)));
      logprob_backward_kernel<scalar_t, V, kBoth><<<grid, kThreads, 0, stream>>>(
          grad.const_data_ptr<T>(), grad.stride(0), sd.const_data_ptr<T>(), x.const_data_ptr<scalar_t>(),
          mean.const_data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), kBoth ? out_x.data_ptr<scalar_t>() : nullptr,
          B, M, average, T(sign));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    auto with_vec = [&](auto vec) {
      if (with_x) {
        launch(vec, std::true_type{});
      } else {
        launch(vec, std::false_type{});
      }
    };
    if (M % kV == 0 && aligned16(x.const_data_ptr()) && aligned16(mean.const_data_ptr()) &&
        aligned16(out.const_data_ptr()) && (!with_x || aligned16(out_x.const_data_ptr()))) {
      with_vec(std::integral_constant<int, kV>{});
    } else {
      with_vec(std::integral_constant<int, 1>{});
    }
  });
  return result();
}

at::Tensor gaussian_logprob_backward_cuda(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& mean,
                                          const at::Tensor& std, bool average, double sign) {
  return logprob_grads_cuda(grad, x, mean, std, average, sign, false)[0];
}

std::tuple<at::Tensor, at::Tensor> gaussian_logprob_grads_cuda(const at::Tensor& grad, const at::Tensor& x,
                                                                const at::Tensor& mean, const at::Tensor& std,
                                                                bool average) {
  auto g = logprob_grads_cuda(grad, x, mean, std, average, 1.0, true);
  return {g[1], g[0]};
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CUDA, m) {
  m.impl("gaussian_logprob", &gaussian_logprob_cuda);
  m.impl("gaussian_logprob_backward", &gaussian_logprob_backward_cuda);
  m.impl("gaussian_logprob_grads", &gaussian_logprob_grads_cuda);
}

}  // namespace rlwg
