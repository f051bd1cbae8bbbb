// Fused per-row sum of (x - mean)^2 and its gradient on the GPU. Forward: each block sums a fixed
// segment of one row (16-byte loads, fp32 lanes, fixed-order block reduction) into a partial; a
// second kernel adds a row's partials in order. The segmentation depends only on the shape, so the
// result is deterministic, with no float atomics. Backward: one pass, 16-byte loads and stores.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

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
__global__ void sq_final_kernel(const T* __restrict__ partial, int64_t parts, T* __restrict__ out) {
  const int64_t b = blockIdx.x;
  T acc = T(0);
  for (int64_t k = threadIdx.x; k < parts; k += 32) acc += partial[b * parts + k];
  for (int o = 16; o > 0; o >>= 1) acc += __shfl_down_sync(0xffffffffu, acc, o);
  if (threadIdx.x == 0) out[b] = acc;
}

template <typename scalar_t, int V>
__global__ void __launch_bounds__(kThreads)
    sq_backward_kernel(const at::opmath_type<scalar_t>* __restrict__ grad, const scalar_t* __restrict__ x,
                       const scalar_t* __restrict__ m, scalar_t* __restrict__ out, int64_t B, int64_t M,
                       at::opmath_type<scalar_t> scale) {
  using T = at::opmath_type<scalar_t>;
  using P = Pack<scalar_t, V>;
  for (int64_t b = blockIdx.y; b < B; b += gridDim.y) {
    const T g = T(2) * scale * grad[b];  // d/dx of (x - mean)^2, times the upstream gradient
    const int64_t row = b * M;
    for (int64_t e = (int64_t(blockIdx.x) * kThreads + threadIdx.x) * V; e < M; e += int64_t(gridDim.x) * kThreads * V) {
      const P px = *reinterpret_cast<const P*>(x + row + e);
      const P pm = *reinterpret_cast<const P*>(m + row + e);
      P po;
#pragma unroll
      for (int l = 0; l < V; ++l) po.v[l] = static_cast<scalar_t>(g * (static_cast<T>(px.v[l]) - static_cast<T>(pm.v[l])));
      *reinterpret_cast<P*>(out + row + e) = po;
    }
  }
}

bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

at::Tensor sum_sq_diff_cuda(const at::Tensor& x_, const at::Tensor& mean_) {
  check_sq_args(x_, mean_);
  const c10::cuda::CUDAGuard guard(x_.device());
  const at::Tensor x = x_.contiguous(), mean = mean_.contiguous();
  const int64_t B = x.size(0);
  const int64_t M = B > 0 ? x.numel() / B : 0;
  at::Tensor out = at::empty({B}, x.options().dtype(opmath_dtype(x.scalar_type())));  // (B,)
  if (B == 0) return out;
  if (M == 0) return out.zero_();
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "sum_sq_diff_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    constexpr int kV = 16 / sizeof(scalar_t);
    auto launch = [&](auto vec) {
      constexpr int V = decltype(vec)::value;
      const int64_t seg = kThreads * V * kUnroll;  // elements per block, fixed by the dtype alone
      const int64_t parts = ceil_div(M, seg);
      at::Tensor partial = at::empty({B, parts}, out.options());  // (B, parts)
      const dim3 grid(unsigned(parts), unsigned(std::min<int64_t>(B, 65535)));
      sq_partial_kernel<scalar_t, V><<<grid, kThreads, 0, stream>>>(x.const_data_ptr<scalar_t>(),
                                                                     mean.const_data_ptr<scalar_t>(), B, M, seg,
                                                                     partial.data_ptr<T>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      sq_final_kernel<T><<<unsigned(B), 32, 0, stream>>>(partial.const_data_ptr<T>(), parts, out.data_ptr<T>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (M % kV == 0 && aligned16(x.const_data_ptr()) && aligned16(mean.const_data_ptr())) {
      launch(std::integral_constant<int, kV>{});
    } else {
      launch(std::integral_constant<int, 1>{});
    }
  });
  return out;
}

at::Tensor sum_sq_diff_backward_cuda(const at::Tensor& grad_, const at::Tensor& x_, const at::Tensor& mean_,
                                     double scale) {
  check_sq_args(x_, mean_);
  const int64_t B = x_.size(0);
  TORCH_CHECK(grad_.dim() == 1 && grad_.size(0) == B, "rlwg::sum_sq_diff_backward: grad must be (", B, ",), got ",
              grad_.sizes());
  const c10::cuda::CUDAGuard guard(x_.device());
  const at::Tensor x = x_.contiguous(), mean = mean_.contiguous();
  const int64_t M = B > 0 ? x.numel() / B : 0;
  at::Tensor out = at::empty_like(x, at::MemoryFormat::Contiguous);  // (B, ...)
  if (B * M == 0) return out;
  const at::Tensor grad = grad_.to(opmath_dtype(x.scalar_type())).contiguous();  // (B,)
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "sum_sq_diff_backward_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    constexpr int kV = 16 / sizeof(scalar_t);
    auto launch = [&](auto vec) {
      constexpr int V = decltype(vec)::value;
      const int64_t blocks = std::min<int64_t>(ceil_div(M, int64_t(kThreads) * V), 65535);
      const dim3 grid(unsigned(blocks), unsigned(std::min<int64_t>(B, 65535)));
      sq_backward_kernel<scalar_t, V><<<grid, kThreads, 0, stream>>>(
          grad.const_data_ptr<T>(), x.const_data_ptr<scalar_t>(), mean.const_data_ptr<scalar_t>(),
          out.data_ptr<scalar_t>(), B, M, T(scale));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (M % kV == 0 && aligned16(x.const_data_ptr()) && aligned16(mean.const_data_ptr()) &&
        aligned16(out.const_data_ptr())) {
      launch(std::integral_constant<int, kV>{});
    } else {
      launch(std::integral_constant<int, 1>{});
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CUDA, m) {
  m.impl("sum_sq_diff", &sum_sq_diff_cuda);
  m.impl("sum_sq_diff_backward", &sum_sq_diff_backward_cuda);
}

}  // namespace rlwg
