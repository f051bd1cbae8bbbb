"""Builds the compiled extension ``rlwg._C`` from ``csrc/``.

A CPU build always; a CUDA build when a CUDA toolkit is found and either a GPU is visible or
``FORCE_CUDA=1`` is set. ``MAX_JOBS`` is honoured by torch's ninja build.
"""

import glob
import os

from setuptools import setup

ROOT = os.path.dirname(os.path.abspath(__file__))


def _extensions():
    from torch.utils.cpp_extension import CUDA_HOME, CppExtension, CUDAExtension

    import torch

    csrc = os.path.join("csrc")
    cpp = sorted(glob.glob(os.path.join(csrc, "*.cpp")) + glob.glob(os.path.join(csrc, "cpu", "*.cpp")))
    cu = sorted(glob.glob(os.path.join(csrc, "cuda", "*.cu")))
    if not cpp:
        return []
    force_cuda = os.environ.get("FORCE_CUDA", "0") == "1"
    use_cuda = bool(cu) and CUDA_HOME is not None and (torch.cuda.is_available() or force_cuda)
    cxx = ["-O3", "-fopenmp"]
    extra = {"cxx": cxx}
    macros = [("TORCH_EXTENSION_NAME", "_C")]
    if use_cuda:
        # No fast math and no FMA contraction: the CUDA kernels then do the same IEEE float
        # operations as the CPU kernels and the PyTorch reference (DTRI counts agree exactly,
        # so3 keeps its accuracy near 0 and pi); the kernels are bound by memory, not arithmetic.
        extra["nvcc"] = ["-O3", "--fmad=false", "-lineinfo"]
        return [
            CUDAExtension(
                "rlwg._C",
                cpp + cu,
                define_macros=macros,
                extra_compile_args=extra,
                extra_link_args=["-fopenmp"],
            )
        ]
    return [
        CppExtension(
            "rlwg._C", cpp, define_macros=macros, extra_compile_args=extra, extra_link_args=["-fopenmp"]
        )
    ]


def _cmdclass():
    from torch.utils.cpp_extension import BuildExtension

    return {"build_ext": BuildExtension.with_options(use_ninja=True)}


setup(ext_modules=_extensions(), cmdclass=_cmdclass())
