// Argument checks shared by the CPU and CUDA entry points (the Python API checks first, with the
// same rules, so these only fire for direct torch.ops.rlwg calls).
#pragma once

#include <ATen/ATen.h>

namespace rlwg {

inline void check_dtri_args(const at::Tensor& ds, const at::Tensor& dt, const at::Tensor& R, const at::Tensor& t,
                            const at::Tensor& Ks, const at::Tensor& Kt, c10::string_view sampling,
                            c10::string_view cuda_kernel) {
  TORCH_CHECK(ds.dim() == 3, "rlwg::dtri_counts: depth_src must be (N, H, W), got ", ds.sizes());
  TORCH_CHECK(dt.sizes() == ds.sizes(), "rlwg::dtri_counts: depth_tgt ", dt.sizes(), " must match depth_src ",
              ds.sizes());
  const int64_t N = ds.size(0);
  TORCH_CHECK(R.dim() == 3 && R.size(0) == N && R.size(1) == 3 && R.size(2) == 3,
              "rlwg::dtri_counts: R must be (N, 3, 3), got ", R.sizes());
  TORCH_CHECK(t.dim() == 2 && t.size(0) == N && t.size(1) == 3, "rlwg::dtri_counts: t must be (N, 3), got ",
              t.sizes());
  for (const at::Tensor* K : {&Ks, &Kt}) {
    TORCH_CHECK(K->dim() == 3 && K->size(0) == N && K->size(1) == 3 && K->size(2) == 3,
                "rlwg::dtri_counts: K_src and K_tgt must be (N, 3, 3), got ", K->sizes());
  }
  for (const at::Tensor* x : {&ds, &dt, &R, &t, &Ks, &Kt}) {
    TORCH_CHECK(x->is_floating_point(), "rlwg::dtri_counts: all inputs must be floating point, got ",
                x->scalar_type());
    TORCH_CHECK(x->device() == ds.device(), "rlwg::dtri_counts: all inputs must be on ", ds.device(), ", got ",
                x->device());
  }
  TORCH_CHECK(ds.scalar_type() == dt.scalar_type(), "rlwg::dtri_counts: depth_src and depth_tgt dtypes differ (",
              ds.scalar_type(), ", ", dt.scalar_type(), ")");
  TORCH_CHECK(sampling == "nearest" || sampling == "bilinear",
              "rlwg::dtri_counts: sampling must be 'nearest' or 'bilinear', got '", std::string(sampling), "'");
  TORCH_CHECK(cuda_kernel == "flat" || cuda_kernel == "tiled" || cuda_kernel == "tiled_gather",
              "rlwg::dtri_counts: cuda_kernel must be 'flat', 'tiled' or 'tiled_gather', got '",
              std::string(cuda_kernel), "'");
  TORCH_CHECK(ds.size(1) < (1 << 24) && ds.size(2) < (1 << 24), "rlwg::dtri_counts: H and W must be < 2^24");
}

// (N, 20) per-pair parameters in the arithmetic type (layout in rlwg.h), built from tiny tensors.
inline at::Tensor dtri_pair_params(const at::Tensor& R, const at::Tensor& t, const at::Tensor& Ks,
                                   const at::Tensor& Kt, at::ScalarType acc) {
  const int64_t N = R.size(0);
  auto k = [](const at::Tensor& K) {
    return at::stack({K.select(1, 0).select(1, 0), K.select(1, 1).select(1, 1), K.select(1, 0).select(1, 2),
                      K.select(1, 1).select(1, 2)},
                     1);  // (N, 4) fx fy cx cy
  };
  return at::cat({R.reshape({N, 9}), t.reshape({N, 3}), k(Ks), k(Kt)}, 1).to(acc).contiguous();  // (N, 20)
}

inline void check_so3_args(const at::Tensor& A, const at::Tensor& B) {
  TORCH_CHECK(A.dim() == 3 && A.size(1) == 3 && A.size(2) == 3, "rlwg::so3_geodesic: R1 must be (P, 3, 3), got ",
              A.sizes());
  TORCH_CHECK(B.sizes() == A.sizes(), "rlwg::so3_geodesic: R2 ", B.sizes(), " must match R1 ", A.sizes(),
              " (the Python wrapper broadcasts)");
  TORCH_CHECK(A.scalar_type() == B.scalar_type() && A.is_floating_point(),
              "rlwg::so3_geodesic: R1 and R2 must share one floating dtype, got ", A.scalar_type(), ", ",
              B.scalar_type());
  TORCH_CHECK(A.device() == B.device(), "rlwg::so3_geodesic: R1 and R2 are on different devices");
}

inline at::ScalarType opmath_dtype(at::ScalarType t) {
  return t == at::kDouble ? at::kDouble : at::kFloat;
}

inline void check_logprob_args(const at::Tensor& x, const at::Tensor& mean, const at::Tensor& std) {
  TORCH_CHECK(x.dim() >= 1, "rlwg::gaussian_logprob: x must be (B, ...)");
  TORCH_CHECK(x.sizes() == mean.sizes(), "rlwg::gaussian_logprob: x ", x.sizes(), " and mean ", mean.sizes(),
              " must have the same shape");
  TORCH_CHECK(x.scalar_type() == mean.scalar_type() && x.is_floating_point(),
              "rlwg::gaussian_logprob: x and mean must share one floating dtype, got ", x.scalar_type(), ", ",
              mean.scalar_type());
  TORCH_CHECK(std.dim() == 1 && std.size(0) == x.size(0) && std.scalar_type() == opmath_dtype(x.scalar_type()),
              "rlwg::gaussian_logprob: std must be (", x.size(0), ",) of ", opmath_dtype(x.scalar_type()), ", got ",
              std.sizes(), " ", std.scalar_type());
  TORCH_CHECK(x.device() == mean.device() && x.device() == std.device(),
              "rlwg::gaussian_logprob: x, mean and std must be on one device");
}

// log(2 pi) / 2
constexpr double kHalfLog2Pi = 0.91893853320467274178;

}  // namespace rlwg
