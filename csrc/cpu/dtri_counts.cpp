// DTRI counts on the CPU: one pass over the source pixels, rows split across threads; each row's
// two counts are the only intermediate (no per-pixel tensors).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "../checks.h"
#include "../rlwg.h"

namespace rlwg {
namespace {

template <typename scalar_t>
void dtri_rows(const at::Tensor& ds, const at::Tensor& dt, const at::Tensor& params, double gamma, double min_depth,
               bool bilinear, int64_t* rows /* (N * H, 2) */) {
  using T = at::opmath_type<scalar_t>;
  const int64_t N = ds.size(0), H = ds.size(1), W = ds.size(2);
  const scalar_t* src = ds.const_data_ptr<scalar_t>();
  const scalar_t* tgt = dt.const_data_ptr<scalar_t>();
  const int64_t sN = ds.stride(0), sH = ds.stride(1), sW = ds.stride(2);
  const int64_t tN = dt.stride(0), tH = dt.stride(1), tW = dt.stride(2);
  const T* P = params.const_data_ptr<T>();
  const T g = T(gamma), md = T(min_depth);
  const int64_t grain = std::max<int64_t>(1, 32768 / std::max<int64_t>(W, 1));
  at::parallel_for(0, N * H, grain, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t n = r / H, i = r % H;
      const T* p = P + n * kPairParams;
      const scalar_t* row = src + n * sN + i * sH;
      const scalar_t* img = tgt + n * tN;
      auto load = [&](int rr, int cc) { return static_cast<T>(img[rr * tH + cc * tW]); };
      int64_t inl = 0, val = 0;
      for (int64_t j = 0; j < W; ++j) {
        const int code = dtri_pixel<T>(static_cast<T>(row[j * sW]), int(i), int(j), p, int(H), int(W), g, md,
                                       bilinear, load);
        val += code & 1;
        inl += code >> 1;
      }
      rows[2 * r] = inl;
      rows[2 * r + 1] = val;
    }
  });
}

std::tuple<at::Tensor, at::Tensor> dtri_counts_cpu(const at::Tensor& depth_src, const at::Tensor& depth_tgt,
                                                   const at::Tensor& R, const at::Tensor& t, const at::Tensor& K_src,
                                                   const at::Tensor& K_tgt, double gamma, double min_depth,
                                                   c10::string_view sampling, c10::string_view cuda_kernel) {
  check_dtri_args(depth_src, depth_tgt, R, t, K_src, K_tgt, sampling, cuda_kernel);
  const int64_t N = depth_src.size(0), H = depth_src.size(1);
  const auto acc = opmath_dtype(depth_src.scalar_type());
  const at::Tensor params = dtri_pair_params(R, t, K_src, K_tgt, acc);  // (N, 20)
  at::Tensor rows = at::empty({N * H, 2}, depth_src.options().dtype(at::kLong));  // (N * H, 2)
  if (N * H * depth_src.size(2) > 0) {
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, depth_src.scalar_type(), "dtri_counts_cpu", [&] {
      dtri_rows<scalar_t>(depth_src, depth_tgt, params, gamma, min_depth, sampling == "bilinear",
                          rows.data_ptr<int64_t>());
    });
  } else {
    rows.zero_();
  }
  const at::Tensor counts = rows.view({N, H, 2}).sum(1);  // (N, 2)
  return {counts.select(1, 0).contiguous(), counts.select(1, 1).contiguous()};
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CPU, m) { m.impl("dtri_counts", &dtri_counts_cpu); }

}  // namespace rlwg
