// SO(3) geodesic angles on the CPU: one pass over the pairs, 18 loads and one store per pair.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "../checks.h"
#include "../rlwg.h"

namespace rlwg {
namespace {

at::Tensor so3_geodesic_cpu(const at::Tensor& R1, const at::Tensor& R2) {
  check_so3_args(R1, R2);
  const at::Tensor A = R1.contiguous(), B = R2.contiguous();
  const int64_t P = A.size(0);
  at::Tensor out = at::empty({P}, A.options().dtype(opmath_dtype(A.scalar_type())));  // (P,)
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, A.scalar_type(), "so3_geodesic_cpu", [&] {
    using T = at::opmath_type<scalar_t>;
    const scalar_t* a = A.const_data_ptr<scalar_t>();
    const scalar_t* b = B.const_data_ptr<scalar_t>();
    T* o = out.data_ptr<T>();
    at::parallel_for(0, P, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t k = begin; k < end; ++k) {
        T ra[9], rb[9];
        for (int e = 0; e < 9; ++e) {
          ra[e] = static_cast<T>(a[9 * k + e]);
          rb[e] = static_cast<T>(b[9 * k + e]);
        }
        o[k] = so3_angle<T>(ra, rb);
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(rlwg, CPU, m) { m.impl("so3_geodesic", &so3_geodesic_cpu); }

}  // namespace rlwg
