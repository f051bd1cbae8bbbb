// DTRI counts on the GPU: one thread per source pixel (grid-stride), counts reduced in registers and
// per block, then one integer atomic per block and count (integer sums are exact in any order).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "../checks.h"
#include "../rlwg.h"
#include "common.cuh"

namespace rlwg {
namespace {

template <typename scalar_t>
__global__ void __launch_bounds__(kThreads)
    dtri_kernel(const scalar_t* __restrict__ src, const scalar_t* __restrict__ tgt,
                const at::opmath_type<scalar_t>* __restrict__ params, int64_t N, int H, int W, int64_t sN, int64_t sH,
                int64_t sW, int64_t tN, int64_t tH, int64_t tW, at::opmath_type<scalar_t> gamma,
                at::opmath_type<scalar_t> min_depth, bool bilinear, unsigned long long* __restrict__ counts) {
  using T = at::opmath_type<scalar_t>;
  __shared__ T p[kPairParams];
  const int64_t HW = int64_t(H) * W;
  for (int64_t n = blockIdx.y; n < N; n += gridDim.y) {
    __syncthreads();
    if (threadIdx.x < kPairParams) p[threadIdx.x] = params[n * kPairParams + threadIdx.x];
    __syncthreads();
    const scalar_t* s = src + n * sN;
    const scalar_t* img = tgt + n * tN;
    auto load = [&](int r, int c) { return static_cast<T>(img[r * tH + c * tW]); };
    int inl = 0, val = 0;
    for (int64_t idx = int64_t(blockIdx.x) * kThreads + threadIdx.x; idx < HW; idx += int64_t(gridDim.x) * kThreads) {
      const int i = int(idx / W), j = int(idx - int64_t(i) * W);
      const int code = dtri_pixel<T>(static_cast<T>(s[i * sH + j * sW]), i, j, p, H, W, gamma, min_depth, bilinear,
                                     load);
      val += code & 1;
      inl += code >> 1;
    }
    inl = block_sum(inl);
    __syncthreads();
    val = block_sum(val);
    if (threadIdx.x == 0) {
      atomicAdd(counts + n, static_cast<unsigned long long>(inl));
      atomicAdd(counts + N + n, static_cast<unsigned long long>(val));
    }
  }
}

std::tuple<at::Tensor, at::Tensor> dtri_counts_cuda(const at::Tensor& depth_src, const at::Tensor& depth_tgt,
                                                    const at::Tensor& R, const at::Tensor& t, const at::Tensor& K_src,
                                                    const at::Tensor& K_tgt, double gamma, double min_depth,
                                                    c10::string_view sampling) {
  check_dtri_args(depth_src, depth_tgt, R, t, K_src, K_tgt, sampling);
  const c10::cuda::CUDAGuard guard(depth_src.device());
  const int64_t N = depth_src.size(0), H = depth_src.size(1), W = depth_src.size(2);
  const auto acc = opmath_dtype(depth_src.scalar_type());
  const at::Tensor params = dtri_pair_params(R, t, K_src, K_tgt, acc);  // (N, 20)
  at::Tensor counts = at::zeros({2, N}, depth_src.options().dtype(at::kLong));  // (2, N) inliers, valid
  if (N * H * W > 0) {
    const int64_t per_pair = std::min<int64_t>(ceil_div(H * W, kThreads * 4), 4096);
    const dim3 grid(unsigned(per_pair), unsigned(std::min<int64_t>(N, 65535)));
    const auto stream = c10::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, depth_src.scalar_type(), "dtri_counts_cuda", [&] {
      using T = at::opmath_type<scalar_t>;
      dtri_kernel<scalar_t><<<grid, kThreads, 0, stream>>>(
          depth_src.const_data_ptr<scalar_t>(), depth_tgt.const_data_ptr<scalar_t>(), params.const_data_ptr<T>(), N,
          int(H), int(W), depth_src.stride(0), depth_src.stride(1), depth_src.stride(2), depth_tgt.stride(0),
          depth_tgt.stride(1), depth_tgt.stride(2), T(gamma), T(min_depth), sampling == "bilinear",
          reinterpret_cast<unsigned long long*>(counts.data_ptr<int64_t>()));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  return {counts[0], counts[1]};
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CUDA, m) { m.impl("dtri_counts", &dtri_counts_cuda); }

}  // namespace rlwg
