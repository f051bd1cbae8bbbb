// SO(3) geodesic angles on the GPU: each block stages its 256 pairs (2 x 9 scalars each) through
// shared memory so the global loads are coalesced; the stride of 9 words between threads hits
// distinct banks.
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
__global__ void __launch_bounds__(kThreads) so3_kernel(const scalar_t* __restrict__ a, const scalar_t* __restrict__ b,
                                                       at::opmath_type<scalar_t>* __restrict__ out, int64_t P) {
  using T = at::opmath_type<scalar_t>;
  __shared__ alignas(16) unsigned char raw[2 * kThreads * 9 * sizeof(scalar_t)];
  scalar_t* sa = reinterpret_cast<scalar_t*>(raw);
  scalar_t* sb = sa + kThreads * 9;
  const int64_t base = int64_t(blockIdx.x) * kThreads;
  const int count = int(min(int64_t(kThreads), P - base));
  for (int e = threadIdx.x; e < count * 9; e += kThreads) {
    sa[e] = a[base * 9 + e];
    sb[e] = b[base * 9 + e];
  }
  __syncthreads();
  if (threadIdx.x < count) {
    T ra[9], rb[9];
#pragma unroll
    for (int e = 0; e < 9; ++e) {
      ra[e] = static_cast<T>(sa[threadIdx.x * 9 + e]);
      rb[e] = static_cast<T>(sb[threadIdx.x * 9 + e]);
    }
    out[base + threadIdx.x] = so3_angle<T>(ra, rb);
  }
}

at::Tensor so3_geodesic_cuda(const at::Tensor& R1, const at::Tensor& R2) {
  check_so3_args(R1, R2);
  const c10::cuda::CUDAGuard guard(R1.device());
  const at::Tensor A = R1.contiguous(), B = R2.contiguous();
  const int64_t P = A.size(0);
  at::Tensor out = at::empty({P}, A.options().dtype(opmath_dtype(A.scalar_type())));  // (P,)
  if (P == 0) return out;
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, A.scalar_type(), "so3_geodesic_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    so3_kernel<scalar_t><<<unsigned(ceil_div(P, kThreads)), kThreads, 0, stream>>>(
        A.const_data_ptr<scalar_t>(), B.const_data_ptr<scalar_t>(), out.data_ptr<T>(), P);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CUDA, m) { m.impl("so3_geodesic", &so3_geodesic_cuda); }

}  // namespace rlwg
