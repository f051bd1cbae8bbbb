"""Builds the compiled extension ``rlwg._C`` from ``csrc/``.

A CPU build always; a CUDA build when a CUDA toolkit is found and either a GPU is visible or
``FORCE_CUDA=1`` is set (``TORCH_CUDA_ARCH_LIST`` picks the targets, e.g. ``9.0`` for the H100).
``MAX_JOBS`` is honoured by torch's ninja build; ``RLWG_BUILD_EXT=0`` builds no extension (a pure
Python package, e.g. for a quick wheel). Without a build, ``rlwg.ops`` compiles ``csrc/``
on first import (see ``rlwg/ops/_loader.py``) or falls back to the PyTorch reference.
"""

import glob
import os

from setuptools import find_packages, setup


def _extensions():
    import torch
    from torch.utils.cpp_extension import CUDA_HOME, CppExtension, CUDAExtension

    if os.environ.get("RLWG_BUILD_EXT", "1") == "0":
        return []
    cpp = sorted(glob.glob(os.path.join("csrc", "*.cpp")) + glob.glob(os.path.join("csrc", "cpu", "*.cpp")))
    cu = sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu")))
    if not cpp:
        return []
    force_cuda = os.environ.get("FORCE_CUDA", "0") == "1"
    use_cuda = bool(cu) and CUDA_HOME is not None and (torch.cuda.is_available() or force_cuda)
    # torch picks the C++ standard its headers need (C++17 or C++20, by version)
    extra = {"cxx": ["-O3", "-fopenmp"]}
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


# configs/ is the source of the shipped configs (the README and CI use configs/NAME.yaml from a clone);
# a wheel carries them as rlwg/configs, where `python -m rlwg.fit --config NAME` finds them.
setup(
    packages=[*find_packages(include=["rlwg*"]), "rlwg.configs"],
    package_dir={"rlwg.configs": "configs"},
    package_data={
        "rlwg": ["weights/*.safetensors", "weights/*.json", "data/synthetic/world.json"],
        "rlwg.configs": ["*.yaml"],
    },
    ext_modules=_extensions(),
    cmdclass=_cmdclass(),
)
