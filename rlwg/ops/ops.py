"""Public entry points of ``rlwg.ops``: validate inputs, then run the compiled ``rlwg::`` op for the
input's device when one is registered, else the PyTorch reference."""

import torch

from rlwg.ops import reference
from rlwg.ops._loader import load_extension

EXTENSION = load_extension()
if EXTENSION.source is not None:
    from rlwg.ops import _meta  # noqa: F401  (register_fake / register_autograd for the rlwg:: ops)

_OPS = ("dtri_counts", "so3_geodesic", "gaussian_logprob")  # each public name is also its rlwg:: op
_DEVICE_KEYS = {"cpu": "CPU", "cuda": "CUDA"}
DTRI_CUDA_KERNELS = ("flat", "tiled", "tiled_gather")


def _has_kernel(name: str, device_type: str) -> bool:
    if EXTENSION.source is None:
        return False
    return torch._C._dispatch_has_kernel_for_dispatch_key(f"rlwg::{name}", _DEVICE_KEYS[device_type])


# Decided once at import: a plain dict lookup keeps torch.compile(fullgraph=True) free of graph breaks.
_KERNELS = {(name, dev): _has_kernel(name, dev) for name in _OPS for dev in _DEVICE_KEYS}


def _compiled(name: str, device: torch.device) -> bool:
    """True when the ``rlwg::`` op ``name`` has a kernel for ``device``."""
    return _KERNELS.get((name, device.type), False)


def backend_info() -> dict:
    """Per op and device type, the implementation that runs and why, e.g.
    ``{"dtri_counts": {"cpu": "rlwg._C (compiled, cpu)", "cuda": ...}, ..., "extension": "..."}``."""
    info: dict = {}
    for name in _OPS:
        per_device = {}
        for dev in _DEVICE_KEYS:
            if _compiled(name, torch.device(dev)):
                per_device[dev] = f"{EXTENSION.source} (compiled, {dev})"
            elif EXTENSION.source is None:
                per_device[dev] = f"pytorch reference ({EXTENSION.detail})"
            else:
                per_device[dev] = f"pytorch reference (the extension was built without {dev} kernels)"
        info[name] = per_device
    info["extension"] = EXTENSION.detail
    return info


def dtri_counts(
    depth_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K_src: torch.Tensor,
    K_tgt: torch.Tensor,
    *,
    gamma: float = reference.DTRI_DEFAULTS["gamma"],
    min_depth: float = reference.DTRI_DEFAULTS["min_depth"],
    sampling: str = reference.DTRI_DEFAULTS["sampling"],
    cuda_kernel: str = "tiled_gather",
) -> tuple[torch.Tensor, torch.Tensor]:
    """DTRI inlier and valid counts, ``(N, H, W)`` depth pairs -> two ``(N,)`` int64 tensors.

    See ``rlwg.ops.reference.dtri_counts`` for the definition (docs/conventions.md, DTRI). ``cuda_kernel``
    picks the GPU kernel: ``"flat"`` (one pixel per thread), ``"tiled"`` (32 x 32 source tiles, four
    pixels per thread, each tile's target footprint staged in shared memory) or ``"tiled_gather"``
    (the same tiles gathering from global memory; the default, the fastest measured:
    benchmarks/results/kernels.md); all give the same counts, other devices ignore it.
    """
    reference.check_tensors("dtri_counts", depth_src=depth_src)
    if cuda_kernel not in DTRI_CUDA_KERNELS:
        raise ValueError(f"dtri_counts: cuda_kernel must be one of {DTRI_CUDA_KERNELS}, got {cuda_kernel!r}")
    if not _compiled("dtri_counts", depth_src.device):
        return reference.dtri_counts(
            depth_src, depth_tgt, R, t, K_src, K_tgt, gamma=gamma, min_depth=min_depth, sampling=sampling
        )
    reference.check_dtri_inputs(depth_src, depth_tgt, R, t, K_src, K_tgt, sampling, gamma, min_depth)
    return torch.ops.rlwg.dtri_counts(
        depth_src, depth_tgt, R, t, K_src, K_tgt, float(gamma), float(min_depth), sampling, cuda_kernel
    )


def so3_geodesic(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle in ``[0, pi]`` of ``R1 @ R2^T`` (``(..., 3, 3)`` each, broadcast), differentiable.

    NaN where either matrix holds NaN or inf: such a matrix is no rotation, so it has no angle."""
    reference.check_tensors("so3_geodesic", R1=R1)
    if not _compiled("so3_geodesic", R1.device):
        angle = reference.so3_geodesic(R1, R2)  # (...)
        finite = torch.isfinite(R1).flatten(-2).all(-1) & torch.isfinite(R2).flatten(-2).all(-1)  # (...)
        return torch.where(finite, angle, float("nan"))  # (...)
    reference.check_so3_inputs(R1, R2)
    batch = torch.broadcast_shapes(R1.shape[:-2], R2.shape[:-2])
    dtype = torch.promote_types(R1.dtype, R2.dtype)
    A = R1.to(dtype).expand(*batch, 3, 3).reshape(-1, 3, 3)  # (P, 3, 3)
    B = R2.to(dtype).expand(*batch, 3, 3).reshape(-1, 3, 3)  # (P, 3, 3)
    return torch.ops.rlwg.so3_geodesic(A, B).reshape(batch)  # (...), NaN where an input is not finite


def gaussian_logprob(x: torch.Tensor, mean: torch.Tensor, std, *, reduction: str = "mean") -> torch.Tensor:
    """Per-sample log-density of ``x`` under ``N(mean, std^2)``, ``(B, ...) -> (B,)``, differentiable
    in ``x``, ``mean`` and ``std``; fp32 accumulation, deterministic, no ``(x - mean)^2`` tensor."""
    reference.check_tensors("gaussian_logprob", x=x)
    if not _compiled("gaussian_logprob", x.device):
        return reference.gaussian_logprob(x, mean, std, reduction=reduction)
    reference.check_logprob_inputs(x, mean, reduction)
    dtype = torch.promote_types(x.dtype, mean.dtype)
    acc = torch.float64 if dtype == torch.float64 else torch.float32
    std_b = reference.std_as_batch(std, x.shape[0], acc, x.device)  # (B,)
    logp, _ = torch.ops.rlwg.gaussian_logprob(x.to(dtype), mean.to(dtype), std_b, reduction == "mean")  # (B,)
    return logp
