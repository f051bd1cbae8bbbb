// SO(3) geodesic angles on the CPU: one pass over the pairs, 18 loads and one store per pair. The
// inputs are read through their strides (row-major, column-major, sliced or broadcast alike), so no
// layout is copied first.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "../checks.h"
#include "../rlwg.h"

namespace rlwg {
namespace {

// Element (k, r, c) of a (P, 3, 3) tensor at p[k * s[0] + r * s[1] + c * s[2]].
struct Strides3 {
  int64_t s[3];
  explicit Strides3(const at::Tensor& x) : s{x.stride(0), x.stride(1), x.stride(2)} {}
  bool row_major() const { return s[0] == 9 && s[1] == 3 && s[2] == 1; }
};

template <typename scalar_t, bool kRowMajor>
void so3_pairs(const scalar_t* a, Strides3 sa, const scalar_t* b, Strides3 sb, at::opmath_type<scalar_t>* o,
               int64_t P) {
  using T = at::opmath_type<scalar_t>;
  at::parallel_for(0, P, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; ++k) {
      T ra[9], rb[9];
      for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) {
          // the compile-time row-major case keeps the contiguous loop free of stride multiplies
          const int64_t ea = kRowMajor ? 9 * k + 3 * r + c : k * sa.s[0] + r * sa.s[1] + c * sa.s[2];
          const int64_t eb = kRowMajor ? 9 * k + 3 * r + c : k * sb.s[0] + r * sb.s[1] + c * sb.s[2];
          ra[3 * r + c] = static_cast<T>(a[ea]);
          rb[3 * r + c] = static_cast<T>(b[eb]);
        }
      }
      o[k] = so3_angle<T>(ra, rb);
    }
  });
}

at::Tensor so3_geodesic_cpu(const at::Tensor& R1, const at::Tensor& R2) {
  check_so3_args(R1, R2);
  const int64_t P = R1.size(0);
  at::Tensor out = at::empty({P}, R1.options().dtype(opmath_dtype(R1.scalar_type())));  // (P,)
  const Strides3 sa(R1), sb(R2);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, R1.scalar_type(), "so3_geodesic_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const scalar_t* a = R1.const_data_ptr<scalar_t>();
    const scalar_t* b = R2.const_data_ptr<scalar_t>();
    T* o = out.data_ptr<T>();
    if (sa.row_major() && sb.row_major()) {
      so3_pairs<scalar_t, true>(a, sa, b, sb, o, P);
    } else {
      so3_pairs<scalar_t, false>(a, sa, b, sb, o, P);
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CPU, m) { m.impl("so3_geodesic", &so3_geodesic_cpu); }

}  // namespace rlwg
