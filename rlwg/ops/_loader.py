"""Finds the compiled ops: the installed ``rlwg._C``, else a cached JIT build of ``csrc/``, else none.

Policy (``RLWG_DISABLE_EXT=1`` skips all of it and forces the PyTorch reference):
1. ``import rlwg._C`` (built by ``pip install --no-build-isolation -e .`` through setup.py).
2. Only in a source checkout (``csrc/ops.cpp`` next to the package) and unless ``RLWG_JIT=0``:
   ``torch.utils.cpp_extension.load`` into ``$RLWG_EXT_CACHE`` (default
   ``~/.cache/rlwg/ext/<torch-version>-<hash of the sources>``). The build runs once per source
   hash and torch version; torch's file lock in that folder makes a second process wait for the
   first one's build instead of compiling again. A build prints one line to stderr before it starts.
3. Otherwise ops run on the reference; a failed load or build warns once, never raises.
"""

import dataclasses
import glob
import hashlib
import importlib
import os
import sys
import warnings
from pathlib import Path

import torch

CSRC = Path(__file__).resolve().parents[2] / "csrc"


@dataclasses.dataclass(frozen=True)
class ExtensionStatus:
    """Which compiled library registered the ``rlwg::`` ops, if any, and why."""

    source: str | None  # "rlwg._C", "jit" or None (PyTorch reference only)
    detail: str


def _sources(with_cuda: bool) -> list[str]:
    cpp = sorted(glob.glob(str(CSRC / "*.cpp")) + glob.glob(str(CSRC / "cpu" / "*.cpp")))
    cu = sorted(glob.glob(str(CSRC / "cuda" / "*.cu"))) if with_cuda else []
    return cpp + cu


def _source_hash(with_cuda: bool) -> str:
    h = hashlib.sha256(f"{torch.__version__}|cuda={with_cuda}".encode())
    for path in _sources(True) + sorted(glob.glob(str(CSRC / "**" / "*.h"), recursive=True)):
        h.update(path.encode())
        h.update(Path(path).read_bytes())
    return h.hexdigest()[:16]


def _jit_build() -> str:
    from torch.utils import cpp_extension

    with_cuda = torch.cuda.is_available() and cpp_extension.CUDA_HOME is not None
    digest = _source_hash(with_cuda)
    cache = os.environ.get("RLWG_EXT_CACHE", os.path.join(Path.home(), ".cache", "rlwg", "ext"))
    build_dir = os.path.join(cache, f"{torch.__version__}-{digest}")
    os.makedirs(build_dir, exist_ok=True)
    name = f"rlwg_C_{digest}"
    if not os.path.exists(os.path.join(build_dir, f"{name}.so")):
        print(
            f"rlwg.ops: compiling the rlwg extension from {CSRC} (once, cached in {build_dir})",
            file=sys.stderr,
        )
    cpp_extension.load(
        name=name,
        sources=_sources(with_cuda),
        extra_cflags=["-O3", "-fopenmp"],
        extra_cuda_cflags=["-O3", "--fmad=false", "-lineinfo"],
        extra_ldflags=["-fopenmp"],
        build_directory=build_dir,
        with_cuda=with_cuda,
        is_python_module=False,
        verbose=False,
    )
    return f"JIT build of csrc/ ({'cpu+cuda' if with_cuda else 'cpu'}) cached in {build_dir}"


def load_extension() -> ExtensionStatus:
    """Load the compiled ops once per process; never raises."""
    if os.environ.get("RLWG_DISABLE_EXT", "0") == "1":
        return ExtensionStatus(None, "RLWG_DISABLE_EXT=1 forces the PyTorch reference")
    try:
        module = importlib.import_module("rlwg._C")
        return ExtensionStatus("rlwg._C", f"installed extension {module.__file__}")
    except ImportError as err:
        missing = f"rlwg._C could not be imported ({err})"
    if not (CSRC / "ops.cpp").exists():
        return ExtensionStatus(None, f"{missing} and there is no csrc/ to build from")
    if os.environ.get("RLWG_JIT", "1") == "0":
        return ExtensionStatus(None, f"{missing} and RLWG_JIT=0 disables the JIT build")
    try:
        return ExtensionStatus("jit", _jit_build())
    except Exception as err:  # a broken toolchain must not break `import rlwg.ops`
        text = " ".join(str(err).split()) or type(err).__name__
        first = text if len(text) <= 300 else text[:300] + " ..."
        warnings.warn(
            f"rlwg.ops: {missing}, and building csrc/ failed ({first}). The ops fall back to the (slower) "
            "PyTorch reference. Fix: `pip install --no-build-isolation -e .` with a C++ compiler, or set "
            "RLWG_DISABLE_EXT=1 to silence this.",
            RuntimeWarning,
            stacklevel=3,
        )
        return ExtensionStatus(None, f"{missing}; JIT build failed: {first}")
