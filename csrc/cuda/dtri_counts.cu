// DTRI counts on the GPU, two kernels with the same counts (integer sums are exact in any order):
// - flat: one thread per source pixel (grid-stride), counts reduced in registers and per block, then
//   one integer atomic per block and count.
// - tiled: a block takes 32 x 32 source tiles, 4 rows per thread, so each thread has four
//   independent source loads and projections in flight. The reprojection is smooth over the image,
//   so a tile lands on a compact target footprint: the block reduces the bounding box of its samples,
//   stages that box from the target depth into shared memory with coalesced row loads, and samples
//   from there; a box too large for the buffer falls back to direct gathers. Counts stay in
//   registers across a pair's tiles, then one block reduction and one atomic per block and count.
// - tiled_gather: the same tiles, each tap gathered from global memory (through L1 / L2), no staging.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <climits>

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

constexpr int kTile = 32;                               // source tile edge (columns = one warp)
constexpr int kRowsPerThread = kTile / (kThreads / kTile);  // 4
constexpr int kFootprint = 4608;                        // staged target elements per block
constexpr int kBatch = 4;                               // footprint loads in flight per thread

__device__ __forceinline__ int warp_min(int v) {
  for (int o = 16; o > 0; o >>= 1) v = min(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}
__device__ __forceinline__ int warp_max(int v) {
  for (int o = 16; o > 0; o >>= 1) v = max(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}

// kStage: sample from the footprint staged in shared memory (else gather each tap from global memory).
// Four blocks per SM (at most 64 registers) keep 1024 threads, 4096 pixels, in flight per SM; the
// bilinear weights need more registers (three blocks, 85), double arithmetic twice as many (two).
template <typename scalar_t, bool kBilinear, bool kStage>
__global__ void __launch_bounds__(kThreads, sizeof(at::opmath_type<scalar_t>) == 8 ? 2 : (kBilinear ? 3 : 4))
    dtri_tiled_kernel(const scalar_t* __restrict__ src, const scalar_t* __restrict__ tgt,
                      const at::opmath_type<scalar_t>* __restrict__ params, int64_t N, int H, int W, int tiles_x,
                      int tiles, int64_t sN, int64_t sH, int64_t sW, int64_t tN, int64_t tH, int64_t tW,
                      at::opmath_type<scalar_t> gamma, at::opmath_type<scalar_t> min_depth,
                      unsigned long long* __restrict__ counts) {
  using T = at::opmath_type<scalar_t>;
  __shared__ T p[kPairParams];
  __shared__ scalar_t foot[kFootprint];
  __shared__ int box[4];  // min row, min column, max row, max column of the tile's taps
  const int tx = threadIdx.x % kTile, ty = threadIdx.x / kTile;
  const int lane = threadIdx.x & 31;
  for (int64_t n = blockIdx.y; n < N; n += gridDim.y) {
    const scalar_t* s = src + n * sN;
    const scalar_t* img = tgt + n * tN;
    int inl = 0, val = 0;
    for (int tile = blockIdx.x; tile < tiles; tile += gridDim.x) {
      const int i0 = (tile / tiles_x) * kTile, j = (tile % tiles_x) * kTile + tx;
      __syncthreads();  // the previous tile's readers of p, box and foot are done
      if (threadIdx.x < kPairParams) p[threadIdx.x] = params[n * kPairParams + threadIdx.x];
      if (threadIdx.x == 0) {
        box[0] = box[1] = INT_MAX;
        box[2] = box[3] = INT_MIN;
      }
      T d[kRowsPerThread];
#pragma unroll
      for (int k = 0; k < kRowsPerThread; ++k) {
        const int i = i0 + ty + k * (kThreads / kTile);
        d[k] = i < H && j < W ? static_cast<T>(s[i * sH + j * sW]) : T(0);  // 0 is an invalid depth
      }
      __syncthreads();
      DtriSample<T> q[kRowsPerThread];
      bool ok[kRowsPerThread];
      int r0 = INT_MAX, c0 = INT_MAX, r1 = INT_MIN, c1 = INT_MIN;
      const T xn = dtri_xn<T>(j, p);  // one column per thread: one division for its four pixels
#pragma unroll
      for (int k = 0; k < kRowsPerThread; ++k) {
        const int i = i0 + ty + k * (kThreads / kTile);
        ok[k] = depth_ok(d[k]) &&
                dtri_project<T>(d[k], xn, dtri_yn<T>(i, p), p, H, W, min_depth, kBilinear, q[k]);
        if (ok[k]) {
          r0 = min(r0, q[k].r);
          c0 = min(c0, q[k].c);
          r1 = max(r1, q[k].r + int(kBilinear));
          c1 = max(c1, q[k].c + int(kBilinear));
        }
      }
      r0 = warp_min(r0);
      c0 = warp_min(c0);
      r1 = warp_max(r1);
      c1 = warp_max(c1);
      if (lane == 0 && r0 <= r1) {
        atomicMin(&box[0], r0);
        atomicMin(&box[1], c0);
        atomicMax(&box[2], r1);
        atomicMax(&box[3], c1);
      }
      __syncthreads();
      const int br = box[0], bc = box[1];
      const bool any = br <= box[2];  // block-uniform, as is `staged`
      const int fh = any ? box[2] - br + 1 : 0, fw = any ? box[3] - bc + 1 : 0;
      const bool staged = kStage && any && int64_t(fh) * fw <= kFootprint;
      if (staged) {
        // Element e = rr * fw + cc of the box goes to foot[e]: consecutive threads read consecutive
        // columns of a row (coalesced), and each thread issues kBatch independent loads before its
        // first shared-memory store. (rr, cc) advance by kThreads elements with one carry, no division.
        const int area = fh * fw;
        const int step_r = kThreads / fw, step_c = kThreads - step_r * fw;
        int rr = int(threadIdx.x) / fw, cc = int(threadIdx.x) - rr * fw;
        for (int e0 = 0; e0 < area; e0 += kBatch * kThreads) {
          scalar_t v[kBatch];
#pragma unroll
          for (int k = 0; k < kBatch; ++k) {
            if (e0 + k * kThreads + int(threadIdx.x) < area) v[k] = img[(br + rr) * tH + (bc + cc) * tW];
            rr += step_r;
            cc += step_c;
            if (cc >= fw) {
              cc -= fw;
              ++rr;
            }
          }
#pragma unroll
          for (int k = 0; k < kBatch; ++k) {
            const int e = e0 + k * kThreads + int(threadIdx.x);
            if (e < area) foot[e] = v[k];
          }
        }
      }
      __syncthreads();
      auto from_foot = [&](int r, int c) { return static_cast<T>(foot[(r - br) * fw + (c - bc)]); };
      auto from_global = [&](int r, int c) { return static_cast<T>(img[r * tH + c * tW]); };
#pragma unroll
      for (int k = 0; k < kRowsPerThread; ++k) {
        if (ok[k]) {
          const int code = staged ? dtri_test<T>(q[k], gamma, kBilinear, from_foot)
                                  : dtri_test<T>(q[k], gamma, kBilinear, from_global);
          val += code & 1;
          inl += code >> 1;
        }
      }
    }
    __syncthreads();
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
                                                    c10::string_view sampling, c10::string_view cuda_kernel) {
  check_dtri_args(depth_src, depth_tgt, R, t, K_src, K_tgt, sampling, cuda_kernel);
  const c10::cuda::CUDAGuard guard(depth_src.device());
  const int64_t N = depth_src.size(0), H = depth_src.size(1), W = depth_src.size(2);
  const auto acc = opmath_dtype(depth_src.scalar_type());
  const at::Tensor params = dtri_pair_params(R, t, K_src, K_tgt, acc);  // (N, 20)
  at::Tensor counts = at::zeros({2, N}, depth_src.options().dtype(at::kLong));  // (2, N) inliers, valid
  if (N * H * W > 0) {
    const auto stream = c10::cuda::getCurrentCUDAStream();
    const bool bilinear = sampling == "bilinear";
    const unsigned pairs = unsigned(std::min<int64_t>(N, 65535));
    auto* out = reinterpret_cast<unsigned long long*>(counts.data_ptr<int64_t>());
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, depth_src.scalar_type(), "dtri_counts_cuda", [&] {
      using T = at::opmath_type<scalar_t>;
      const scalar_t* ds = depth_src.const_data_ptr<scalar_t>();
      const scalar_t* dt = depth_tgt.const_data_ptr<scalar_t>();
      const T* pp = params.const_data_ptr<T>();
      if (cuda_kernel != "flat") {
        const int tiles_x = int(ceil_div(W, kTile));
        const int tiles = int(ceil_div(H, kTile)) * tiles_x;
        const dim3 grid(unsigned(std::min<int64_t>(tiles, 65535)), pairs);
        auto launch = [&](auto kernel) {
          kernel<<<grid, kThreads, 0, stream>>>(ds, dt, pp, N, int(H), int(W), tiles_x, tiles, depth_src.stride(0),
                                                depth_src.stride(1), depth_src.stride(2), depth_tgt.stride(0),
                                                depth_tgt.stride(1), depth_tgt.stride(2), T(gamma), T(min_depth), out);
        };
        const bool stage = cuda_kernel == "tiled";
        if (bilinear) {
          launch(stage ? dtri_tiled_kernel<scalar_t, true, true> : dtri_tiled_kernel<scalar_t, true, false>);
        } else {
          launch(stage ? dtri_tiled_kernel<scalar_t, false, true> : dtri_tiled_kernel<scalar_t, false, false>);
        }
      } else {
        const int64_t per_pair = std::min<int64_t>(ceil_div(H * W, kThreads * 4), 4096);
        const dim3 grid(unsigned(per_pair), pairs);
        dtri_kernel<scalar_t><<<grid, kThreads, 0, stream>>>(
            ds, dt, pp, N, int(H), int(W), depth_src.stride(0), depth_src.stride(1), depth_src.stride(2),
            depth_tgt.stride(0), depth_tgt.stride(1), depth_tgt.stride(2), T(gamma), T(min_depth), bilinear, out);
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  return {counts[0], counts[1]};
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CUDA, m) { m.impl("dtri_counts", &dtri_counts_cuda); }

}  // namespace rlwg
