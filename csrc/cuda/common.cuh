// Launch helpers shared by the CUDA kernels.
#pragma once

#include <cstdint>

namespace rlwg {

constexpr int kThreads = 256;

// A 16-byte (or smaller) packet of N scalars, so each thread issues one wide load.
template <typename T, int N>
struct alignas(sizeof(T) * N) Pack {
  T v[N];
};

// Sum over the block in a fixed order (warp shuffles, then the first warp over the warp sums):
// the same inputs always give the same bits. Every thread returns; thread 0 holds the total.
template <typename T>
__device__ __forceinline__ T block_sum(T v) {
  __shared__ T warp_sums[kThreads / 32];
  for (int o = 16; o > 0; o >>= 1) v += __shfl_down_sync(0xffffffffu, v, o);
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  if (lane == 0) warp_sums[warp] = v;
  __syncthreads();
  v = threadIdx.x < kThreads / 32 ? warp_sums[threadIdx.x] : T(0);
  if (warp == 0) {
    for (int o = 16; o > 0; o >>= 1) v += __shfl_down_sync(0xffffffffu, v, o);
  }
  return v;
}

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

}  // namespace rlwg
