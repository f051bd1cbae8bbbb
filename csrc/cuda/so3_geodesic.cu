// SO(3) geodesic angles on the GPU, reading the inputs through their strides (no layout copy).
// When each input's pairs lie densely one after another (a pair stride of 9 and the two matrix
// strides 3 and 1 in either order: row- and column-major alike), a block stages its 256 pairs through
// shared memory with coalesced 16-byte loads and each thread then reads its own pair from shared
// memory through the matrix strides; the stride of 9 words between threads hits distinct banks.
// Any other layout (slices, broadcasts) loads each element through its strides directly.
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

struct MatStrides {
  int64_t pair, row, col;
};

MatStrides strides_of(const at::Tensor& x) { return {x.stride(0), x.stride(1), x.stride(2)}; }

bool dense_pairs(const MatStrides& s) {
  return s.pair == 9 && ((s.row == 3 && s.col == 1) || (s.row == 1 && s.col == 3));
}

// Copies `count` consecutive pairs (count * 9 scalars from `src`) into shared memory; 16 bytes a load
// for a full, aligned block.
template <typename scalar_t>
__device__ __forceinline__ void stage(const scalar_t* __restrict__ src, scalar_t* dst, int count, bool vec) {
  constexpr int kPerPack = 16 / sizeof(scalar_t);
  if (vec && count == kThreads) {
    // kThreads * 9 scalars per block is a whole number of 16-byte packets for every dtype
    const uint4* s4 = reinterpret_cast<const uint4*>(src);
    uint4* d4 = reinterpret_cast<uint4*>(dst);
    for (int e = threadIdx.x; e < kThreads * 9 / kPerPack; e += kThreads) d4[e] = s4[e];
  } else {
    for (int e = threadIdx.x; e < count * 9; e += kThreads) dst[e] = src[e];
  }
}

template <typename scalar_t, bool kDense>
__global__ void __launch_bounds__(kThreads) so3_kernel(const scalar_t* __restrict__ a, MatStrides sa,
                                                       const scalar_t* __restrict__ b, MatStrides sb, bool vec,
                                                       at::opmath_type<scalar_t>* __restrict__ out, int64_t P) {
  using T = at::opmath_type<scalar_t>;
  const int64_t base = int64_t(blockIdx.x) * kThreads;
  const int count = int(min(int64_t(kThreads), P - base));
  T ra[9], rb[9];
  if constexpr (kDense) {
    __shared__ alignas(16) unsigned char raw[2 * kThreads * 9 * sizeof(scalar_t)];
    scalar_t* sha = reinterpret_cast<scalar_t*>(raw);
    scalar_t* shb = sha + kThreads * 9;
    stage(a + base * 9, sha, count, vec);
    stage(b + base * 9, shb, count, vec);
    __syncthreads();
    if (threadIdx.x >= count) return;
    const int k = threadIdx.x * 9;
#pragma unroll
    for (int r = 0; r < 3; ++r) {
#pragma unroll
      for (int c = 0; c < 3; ++c) {
        ra[3 * r + c] = static_cast<T>(sha[k + r * int(sa.row) + c * int(sa.col)]);
        rb[3 * r + c] = static_cast<T>(shb[k + r * int(sb.row) + c * int(sb.col)]);
      }
    }
  } else {
    if (threadIdx.x >= count) return;
    const int64_t k = base + threadIdx.x;
    const scalar_t* pa = a + k * sa.pair;
    const scalar_t* pb = b + k * sb.pair;
#pragma unroll
    for (int r = 0; r < 3; ++r) {
#pragma unroll
      for (int c = 0; c < 3; ++c) {
        ra[3 * r + c] = static_cast<T>(pa[r * sa.row + c * sa.col]);
        rb[3 * r + c] = static_cast<T>(pb[r * sb.row + c * sb.col]);
      }
    }
  }
  out[base + threadIdx.x] = so3_angle<T>(ra, rb);
}

bool aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

at::Tensor so3_geodesic_cuda(const at::Tensor& R1, const at::Tensor& R2) {
  check_so3_args(R1, R2);
  const c10::cuda::CUDAGuard guard(R1.device());
  const int64_t P = R1.size(0);
  at::Tensor out = at::empty({P}, R1.options().dtype(opmath_dtype(R1.scalar_type())));  // (P,)
  if (P == 0) return out;
  const MatStrides sa = strides_of(R1), sb = strides_of(R2);
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, R1.scalar_type(), "so3_geodesic_cuda", [&] {
    using T = at::opmath_type<scalar_t>;
    const scalar_t* a = R1.const_data_ptr<scalar_t>();
    const scalar_t* b = R2.const_data_ptr<scalar_t>();
    const unsigned blocks = unsigned(ceil_div(P, kThreads));
    if (dense_pairs(sa) && dense_pairs(sb)) {
      so3_kernel<scalar_t, true><<<blocks, kThreads, 0, stream>>>(a, sa, b, sb, aligned16(a) && aligned16(b),
                                                                   out.data_ptr<T>(), P);
    } else {
      so3_kernel<scalar_t, false><<<blocks, kThreads, 0, stream>>>(a, sa, b, sb, false, out.data_ptr<T>(), P);
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CUDA, m) { m.impl("so3_geodesic", &so3_geodesic_cuda); }

}  // namespace rlwg
