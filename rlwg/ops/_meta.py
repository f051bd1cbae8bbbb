"""Fake-tensor kernels and autograd formulas of the ``rlwg::`` ops, so they work under meta tensors,
``torch.compile(fullgraph=True)`` and ``torch.autograd``. Imported only once the library is loaded."""

import math

import torch


def _acc(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


@torch.library.register_fake("rlwg::dtri_counts")
def _dtri_counts_fake(
    depth_src, depth_tgt, R, t, K_src, K_tgt, gamma, min_depth, sampling, cuda_kernel="tiled_gather"
):
    N = depth_src.shape[0]
    return depth_src.new_empty((N,), dtype=torch.int64), depth_src.new_empty((N,), dtype=torch.int64)


@torch.library.register_fake("rlwg::so3_geodesic")
def _so3_geodesic_fake(R1, R2):
    return R1.new_empty(R1.shape[:-2], dtype=_acc(R1.dtype))


@torch.library.register_fake("rlwg::gaussian_logprob")
def _gaussian_logprob_fake(x, mean, std, average):
    return std.new_empty((x.shape[0],)), std.new_empty((x.shape[0],))


@torch.library.register_fake("rlwg::gaussian_logprob_backward")
def _gaussian_logprob_backward_fake(grad, x, mean, std, average, sign):
    return x.new_empty(x.shape)


@torch.library.register_fake("rlwg::gaussian_logprob_grads")
def _gaussian_logprob_grads_fake(grad, x, mean, std, average):
    return x.new_empty(x.shape), x.new_empty(x.shape)


def _logprob_setup(ctx, inputs, output):
    x, mean, std, average = inputs
    _, sq = output
    ctx.mark_non_differentiable(sq)  # a by-product for the std gradient, not part of the density
    ctx.save_for_backward(x, mean, std, sq)
    ctx.average = average


def _logprob_backward(ctx, grad, _grad_sq):
    """log p = -sq / (2 std^2) - M (log std + log(2 pi) / 2) (over M when averaged), so
    d/dmean = (x - mean) / std^2 = -d/dx (one fused pass for either or both) and
    d/dstd = sq / std^3 - M / std."""
    x, mean, std, sq = ctx.saved_tensors
    grad_x = grad_mean = grad_std = None
    if ctx.needs_input_grad[0] and ctx.needs_input_grad[1]:
        grad_x, grad_mean = torch.ops.rlwg.gaussian_logprob_grads(grad, x, mean, std, ctx.average)  # (B, ...)
    elif ctx.needs_input_grad[1]:
        grad_mean = torch.ops.rlwg.gaussian_logprob_backward(grad, x, mean, std, ctx.average, 1.0)  # (B, ...)
    elif ctx.needs_input_grad[0]:
        grad_x = torch.ops.rlwg.gaussian_logprob_backward(grad, x, mean, std, ctx.average, -1.0)  # (B, ...)
    if ctx.needs_input_grad[2]:
        M = math.prod(x.shape[1:])
        grad_std = grad * (sq / std**3 - M / std) / (M if ctx.average else 1)  # (B,)
    return grad_x, grad_mean, grad_std, None


torch.library.register_autograd("rlwg::gaussian_logprob", _logprob_backward, setup_context=_logprob_setup)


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
