"""Direct photometric refinement of consecutive relative poses (Gauss-Newton on SE(3)).

A feed-forward pose regressor is accurate to a fraction of the motion; what the rewards need is
sub-degree rotation at frame 12 and relative poses that agree with the depth maps (DTRI). Given
each frame's depth, the relative pose of consecutive frames ``(t-1, t)`` is refined by minimising
the robust grey-level residual ``I_t(pi(R X + t)) - I_{t-1}(p)`` over the pixels of frame ``t-1``
(direct image alignment, as in LSD-SLAM / DSO), starting from the network's estimate, first on
blurred images (wide basin) then on sharper ones. Weight-free, batched over clips and pairs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.evaluators.corruptions import gaussian_blur
from rlwg.geometry import backproject, compose, invert, rotvec_to_matrix


def _sample(img: Tensor, uv: Tensor, H: int, W: int) -> Tensor:
    """Bilinear samples ``(N, C, P)`` of ``img (N, C, H, W)`` at pixel coordinates ``uv (N, P, 2)``."""
    grid = torch.stack([2 * uv[..., 0] / (W - 1) - 1, 2 * uv[..., 1] / (H - 1) - 1], -1)  # (N, P, 2)
    return F.grid_sample(img, grid[:, None], mode="bilinear", align_corners=True)[:, :, 0]  # (N, C, P)


def align_pair(
    src: Tensor,
    dst: Tensor,
    depth: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    iters: int = 8,
    damping: float = 1e-3,
) -> tuple[Tensor, Tensor]:
    """Refine ``X_dst = R X_src + t`` for ``N`` image pairs by robust Gauss-Newton.

    ``src, dst (N, H, W)`` grey images, ``depth (N, H, W)`` z-depth of ``src`` (non-finite = unused),
    ``K (3, 3)``, initial ``R (N, 3, 3)``, ``t (N, 3)``. Returns the refined ``(R, t)``.
    """
    N, H, W = src.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ok = torch.isfinite(depth) & (depth > 0)  # (N, H, W)
    X = backproject(torch.where(ok, depth, torch.ones_like(depth)), K).view(N, -1, 3)  # (N, P, 3)
    ok = ok.view(N, -1)  # (N, P)
    i_src = src.view(N, -1)  # (N, P)
    gy, gx = torch.gradient(dst, dim=(-2, -1))  # (N, H, W) each, central differences
    stack = torch.stack([dst, gx, gy], 1)  # (N, 3, H, W)
    for _ in range(iters):
        Xd = (R @ X.transpose(1, 2)).transpose(1, 2) + t[:, None]  # (N, P, 3)
        x, y, z = Xd.unbind(-1)  # (N, P)
        zs = z.clamp_min(1e-3)
        uv = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)  # (N, P, 2)
        inside = (
            ok
            & (z > 0.05)
            & (uv[..., 0] >= 1)
            & (uv[..., 0] <= W - 2)
            & (uv[..., 1] >= 1)
            & (uv[..., 1] <= H - 2)
        )
        i_dst, g_u, g_v = _sample(stack, uv, H, W).unbind(1)  # (N, P) each
        r = torch.where(inside, i_dst - i_src, torch.zeros_like(i_src))  # (N, P)
        # d(uv)/dX of the pinhole, times dX/dxi = [I | -[X]x] for the left perturbation exp(xi) T.
        du = torch.stack([fx / zs, torch.zeros_like(zs), -fx * x / zs**2], -1)  # (N, P, 3)
        dv = torch.stack([torch.zeros_like(zs), fy / zs, -fy * y / zs**2], -1)  # (N, P, 3)
        g = g_u[..., None] * du + g_v[..., None] * dv  # (N, P, 3) dI/dX
        J = torch.cat([g, torch.cross(Xd, g, dim=-1)], -1)  # (N, P, 6): dI/dv = g, dI/dw = X x g
        scale = 1.4826 * torch.where(inside, r.abs(), torch.full_like(r, float("nan"))).nanmedian(1).values
        k = 1.345 * scale.clamp_min(1e-4)[:, None]  # (N, 1) Huber threshold
        w = torch.where(
            inside, torch.where(r.abs() <= k, torch.ones_like(r), k / r.abs().clamp_min(1e-12)), 0
        )
        A = torch.einsum("np,npi,npj->nij", w, J, J)  # (N, 6, 6)
        b = torch.einsum("np,npi,np->ni", w, J, r)  # (N, 6)
        A = A + damping * (A.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True)[..., None] + 1e-9) * torch.eye(
            6, device=A.device, dtype=A.dtype
        )
        enough = inside.sum(1) >= 64  # (N,) too little overlap: keep the estimate
        # solve_ex: the same LU solve without solve's error check, which waits for the GPU every iteration
        xi = torch.linalg.solve_ex(A, -b[..., None])[0][..., 0] * enough[:, None]  # (N, 6)
        dR = rotvec_to_matrix(xi[:, 3:])  # (N, 3, 3), exp of the rotation part: no host sync, graph-safe
        R, t = compose(dR, xi[:, :3], R, t)  # exp(xi) T, with the translation part to first order
    return R, t


def refine_pair(
    gray: Tensor, depth_src: Tensor, R: Tensor, t: Tensor, K: Tensor, iters=(8, 8), align=align_pair
) -> tuple[Tensor, Tensor]:
    """Refine ``X_1 = R X_0 + t`` of ``B`` grey image pairs ``gray (B, 2, H, W)`` given image 0's depth
    ``depth_src (B, H, W)``, from ``R (B, 3, 3)``, ``t (B, 3)``: one Gauss-Newton stage per entry of
    ``iters``, on images blurred by sigma 1.5, then 0.7 px, each by ``align`` (:func:`align_pair`, or a
    compiled version of it)."""
    R, t, K = R.float(), t.float(), K.float()
    for stage, (sigma, n) in enumerate(zip((1.5, 0.7), iters)):
        blurred = gaussian_blur(gray[:, :, None], sigma, radius=4 - stage)[:, :, 0]  # (B, 2, H, W)
        R, t = align(blurred[:, 0], blurred[:, 1], depth_src.float(), K, R, t, iters=n)
    return R, t


def chain(R_rel: Tensor, t_rel: Tensor) -> tuple[Tensor, Tensor]:
    """Poses relative to frame 0 ``(B, T, ...)`` from consecutive ``X_t = R_rel X_{t-1} + t_rel``:
    ``T_0t = T_0,t-1 @ T_rel^-1``."""
    B, n = R_rel.shape[:2]
    Rs = [torch.eye(3, device=R_rel.device, dtype=R_rel.dtype).expand(B, 3, 3)]
    ts = [torch.zeros(B, 3, device=R_rel.device, dtype=R_rel.dtype)]
    for i in range(n):
        R, t = compose(Rs[-1], ts[-1], *invert(R_rel[:, i], t_rel[:, i]))
        Rs.append(R)
        ts.append(t)
    return torch.stack(Rs, 1), torch.stack(ts, 1)


def depth_ratio(depth_src: Tensor, depth_dst: Tensor, R: Tensor, t: Tensor, K: Tensor) -> Tensor:
    """Median over overlapping pixels of ``D_dst(p') / z'``: the scale of ``depth_dst`` relative to the
    depth ``depth_src`` predicts for it through ``(R, t)`` (``(N, H, W)`` each -> ``(N,)``, 1 if none)."""
    N, H, W = depth_src.shape
    ok = torch.isfinite(depth_src) & (depth_src > 0)  # (N, H, W)
    X = backproject(torch.where(ok, depth_src, torch.ones_like(depth_src)), K).view(N, -1, 3)  # (N, P, 3)
    Xd = (R @ X.transpose(1, 2)).transpose(1, 2) + t[:, None]  # (N, P, 3)
    z = Xd[..., 2].clamp_min(1e-3)  # (N, P)
    uv = torch.stack(
        [K[0, 0] * Xd[..., 0] / z + K[0, 2], K[1, 1] * Xd[..., 1] / z + K[1, 2]], -1
    )  # (N, P, 2)
    inside = (
        ok.view(N, -1)
        & (Xd[..., 2] > 0.05)
        & (uv >= 0).all(-1)
        & (uv[..., 0] <= W - 1)
        & (uv[..., 1] <= H - 1)
    )
    finite = torch.where(torch.isfinite(depth_dst), depth_dst, torch.zeros_like(depth_dst))[
        :, None
    ]  # (N, 1, H, W)
    sampled = _sample(finite, uv, H, W)[:, 0]  # (N, P)
    good = inside & (sampled > 0)
    ratio = torch.where(good, sampled / z, torch.full_like(z, float("nan"))).nanmedian(1).values  # (N,)
    return torch.where(torch.isfinite(ratio), ratio, torch.ones_like(ratio))


def refine_clip(
    video: Tensor,
    depth: Tensor,
    R_rel: Tensor,
    t_rel: Tensor,
    K: Tensor,
    iters: tuple[int, ...] = (8, 8),
    align=align_pair,
    parallel: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """Refine a clip's geometry frame by frame: each consecutive pose by :func:`refine_pair`,
    then the next depth map rescaled so that it agrees with the depth carried from the previous one
    (a per-frame depth scale is what a monocular regressor gets least consistent across frames).

    ``video (B, T, 3, H, W)``, ``depth (B, T, H, W)``, ``R_rel (B, T-1, 3, 3)``, ``t_rel (B, T-1, 3)``
    -> refined ``(R_rel, t_rel, depth)``, every frame in frame 0's depth scale. ``align``: the
    Gauss-Newton stage (:func:`align_pair` or a compiled version of it).

    ``parallel``: refine every pair at once, each with its own frame's depth as regressed, then chain the
    depth scales (``c_0 = 1``, ``c_{i+1} = c_i r_i`` with ``r_i`` the depth ratio of pair ``i``) and divide
    each pair's translation by its source frame's ``c_i``. One batch of ``B (T-1)`` pairs instead of ``T - 1``
    batches of ``B``: the same result where the alignment is scale-equivariant; it is not exactly (the
    damping, the depth floor, and the regressor's metric translation as the start), so its readings differ
    from the sequential ones slightly.
    """
    B, T = video.shape[:2]
    gray = video.float().mean(2)  # (B, T, H, W)
    depth = depth.float().clone()
    if parallel:
        H, W = gray.shape[-2:]
        pairs = torch.stack([gray[:, :-1], gray[:, 1:]], 2).reshape(-1, 2, H, W)  # (B(T-1), 2, H, W)
        src, dst = depth[:, :-1].reshape(-1, H, W), depth[:, 1:].reshape(-1, H, W)  # (B(T-1), H, W)
        R, t = refine_pair(pairs, src, R_rel.reshape(-1, 3, 3), t_rel.reshape(-1, 3), K, iters, align)
        ratio = depth_ratio(src, dst, R, t, K.float()).view(B, T - 1)  # (B, T-1)
        c = torch.cat([ratio.new_ones(B, 1), ratio.cumprod(1)], 1)  # (B, T), frame i's scale
        t = t.view(B, T - 1, 3) / c[:, :-1, None]  # (B, T-1, 3)
        return R.view(B, T - 1, 3, 3), t, depth / c[:, :, None, None]
    Rs, ts = [], []
    for i in range(T - 1):
        R, t = refine_pair(gray[:, i : i + 2], depth[:, i], R_rel[:, i], t_rel[:, i], K, iters, align)
        scale = depth_ratio(depth[:, i], depth[:, i + 1], R, t, K.float())  # (B,)
        depth[:, i + 1] = depth[:, i + 1] / scale[:, None, None]
        Rs.append(R)
        ts.append(t)
    return torch.stack(Rs, 1), torch.stack(ts, 1), depth
