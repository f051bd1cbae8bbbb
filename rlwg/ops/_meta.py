"""Fake-tensor kernels and autograd formulas of the ``rlwg::`` ops, so they work under meta tensors,
``torch.compile(fullgraph=True)`` and ``torch.autograd``. Imported only once the library is loaded."""

import torch


def _acc(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


@torch.library.register_fake("rlwg::dtri_counts")
def _dtri_counts_fake(depth_src, depth_tgt, R, t, K_src, K_tgt, gamma, min_depth, sampling):
    N = depth_src.shape[0]
    return depth_src.new_empty((N,), dtype=torch.int64), depth_src.new_empty((N,), dtype=torch.int64)


@torch.library.register_fake("rlwg::so3_geodesic")
def _so3_geodesic_fake(R1, R2):
    return R1.new_empty(R1.shape[:-2], dtype=_acc(R1.dtype))


@torch.library.register_fake("rlwg::sum_sq_diff")
def _sum_sq_diff_fake(x, mean):
    return x.new_empty((x.shape[0],), dtype=_acc(x.dtype))


@torch.library.register_fake("rlwg::sum_sq_diff_backward")
def _sum_sq_diff_backward_fake(grad, x, mean, scale):
    return x.new_empty(x.shape)


def _sum_sq_diff_setup(ctx, inputs, output):
    x, mean = inputs
    ctx.save_for_backward(x, mean)


def _sum_sq_diff_backward(ctx, grad):
    """d/dx sum (x - mean)^2 = 2 (x - mean) = -d/dmean, one fused pass per needed gradient."""
    x, mean = ctx.saved_tensors
    grad_x = grad_mean = None
    if ctx.needs_input_grad[0]:
        grad_x = torch.ops.rlwg.sum_sq_diff_backward(grad, x, mean, 1.0)  # (B, ...)
    if ctx.needs_input_grad[1]:
        grad_mean = (
            -grad_x if grad_x is not None else torch.ops.rlwg.sum_sq_diff_backward(grad, x, mean, -1.0)
        )
    return grad_x, grad_mean


torch.library.register_autograd("rlwg::sum_sq_diff", _sum_sq_diff_backward, setup_context=_sum_sq_diff_setup)


def _so3_setup(ctx, inputs, output):
    R1, R2 = inputs
    ctx.save_for_backward(R1, R2)


def _skew(a: torch.Tensor) -> torch.Tensor:
    """(P, 3) -> (P, 3, 3) cross-product matrices [a]_x."""
    zero = torch.zeros_like(a[:, 0])
    x, y, z = a.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)


def _so3_geodesic_backward(ctx, grad):
    """theta = atan2(s, c) with s = |vee(skew(R1 R2^T))|, c = (tr(R1 R2^T) - 1) / 2 and unit axis a:
    dtheta/dR1 = (c [a]_x R2 - s R2) / (2 (s^2 + c^2)), dtheta/dR2 = -(c [a]_x R1 + s R1) / (2 (s^2 + c^2)).
    At theta = 0 or pi the axis is undefined (s = 0) and the axis term is dropped: a finite subgradient."""
    R1, R2 = ctx.saved_tensors
    f = _acc(R1.dtype)
    A, B = R1.to(f), R2.to(f)  # (P, 3, 3)
    M = A @ B.transpose(-1, -2)  # (P, 3, 3)
    w = torch.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)  # (P, 3)
    s = torch.linalg.vector_norm(w, dim=-1) * 0.5  # (P,)
    c = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5  # (P,)
    axis = torch.where(s[:, None] > 0, w / (2.0 * s[:, None]).clamp_min(torch.finfo(f).tiny), 0.0)  # (P, 3)
    ax = _skew(axis)  # (P, 3, 3)
    k = (grad.to(f) / (2.0 * (s * s + c * c)).clamp_min(torch.finfo(f).tiny))[:, None, None]  # (P, 1, 1)
    c3, s3 = c[:, None, None], s[:, None, None]
    grad_R1 = k * (c3 * (ax @ B) - s3 * B)  # (P, 3, 3)
    grad_R2 = -k * (c3 * (ax @ A) + s3 * A)  # (P, 3, 3)
    return grad_R1.to(R1.dtype), grad_R2.to(R2.dtype)


torch.library.register_autograd("rlwg::so3_geodesic", _so3_geodesic_backward, setup_context=_so3_setup)
