// Schemas of the rlwg:: custom ops. Kernels: cpu/*.cpp (CPU) and cuda/*.cu (CUDA); fake tensors
// and autograd: rlwg/ops/_meta.py; reference and oracle: rlwg/ops/reference.py.
#include <Python.h>
#include <torch/library.h>

#define RLWG_CONCAT_(a, b) a##b
#define RLWG_CONCAT(a, b) RLWG_CONCAT_(a, b)
#define RLWG_STR_(a) #a
#define RLWG_STR(a) RLWG_STR_(a)

// `import rlwg._C` needs a Python module; loading it runs the TORCH_LIBRARY registrations below,
// after which the ops live in torch.ops.rlwg.
extern "C" PyMODINIT_FUNC RLWG_CONCAT(PyInit_, TORCH_EXTENSION_NAME)(void) {
  static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, RLWG_STR(TORCH_EXTENSION_NAME), nullptr, -1, nullptr};
  return PyModule_Create(&module);
}

TORCH_LIBRARY(rlwg, m) {
  // DTRI counts per pair: depths (N, H, W), R (N, 3, 3), t (N, 3), K (N, 3, 3) -> int64 (N,) twice.
  // cuda_kernel picks the GPU kernel ("flat": one pixel per thread, "tiled": source tiles whose
  // target footprint is staged in shared memory, "tiled_gather": the same tiles gathering from global
  // memory); all give the same counts, the CPU ignores it.
  m.def(
      "dtri_counts(Tensor depth_src, Tensor depth_tgt, Tensor R, Tensor t, Tensor K_src, Tensor K_tgt, "
      "float gamma, float min_depth, str sampling, str cuda_kernel=\"tiled_gather\") -> (Tensor inliers, Tensor valid)");
  // Geodesic angle of R1 @ R2^T: (P, 3, 3) twice -> (P,), fp32 (fp64 for fp64 inputs).
  m.def("so3_geodesic(Tensor R1, Tensor R2) -> Tensor");
  // Per-row Gaussian log-density over all non-batch dims, x and mean (B, ...), std (B,) in the
  // accumulation dtype -> log p (B,) (averaged over the M elements when `average`) and the row's
  // sum of (x - mean)^2 (B,), both fp32 (fp64 for fp64), accumulated in fp32.
  m.def("gaussian_logprob(Tensor x, Tensor mean, Tensor std, bool average) -> (Tensor logp, Tensor sq)");
  // sign * grad[b] * (x - mean) / (std[b]^2 (M if average else 1)), in x's dtype: d log p / d mean
  // for sign = 1, d log p / d x for sign = -1, in one pass.
  m.def(
      "gaussian_logprob_backward(Tensor grad, Tensor x, Tensor mean, Tensor std, bool average, float sign) "
      "-> Tensor");
  // Both gradients of gaussian_logprob in one pass over x and mean: (d log p / d x, d log p / d mean),
  // the second as gaussian_logprob_backward with sign = 1, the first its negation.
  m.def(
      "gaussian_logprob_grads(Tensor grad, Tensor x, Tensor mean, Tensor std, bool average) "
      "-> (Tensor grad_x, Tensor grad_mean)");
}
