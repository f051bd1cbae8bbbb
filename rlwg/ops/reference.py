"""Pure-PyTorch versions of the rlwg kernels: the fallback when ``rlwg._C`` is absent and the oracle
the compiled kernels are tested against.

Each function here follows ``docs/conventions.md`` to the letter (pixel centres at integer
coordinates, nearest sampling at ``floor(u + 0.5)``, the DTRI validity rules) and performs the same
float operations in the same order as the kernels in ``csrc/``, so the two agree to rounding.
They materialise per-pixel / per-element intermediates; the compiled kernels do not.
"""

import math

import torch

SAMPLING_MODES = ("nearest", "bilinear")
# DTRI's options and their defaults, for the op, the metrics and the reward (gamma: MapAnything's 1.03
# depth-ratio threshold, docs/conventions.md)
DTRI_DEFAULTS = {"gamma": 0.03, "min_depth": 1e-3, "sampling": "nearest"}
REDUCTIONS = ("mean", "sum")
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _opmath(*tensors: torch.Tensor) -> torch.dtype:
    """float64 when any input is float64, else float32 (the kernels' arithmetic type)."""
    return torch.float64 if any(x.dtype == torch.float64 for x in tensors) else torch.float32


def check_tensors(op: str, **tensors) -> None:
    """Raise a TypeError naming the first argument of ``op`` that is not a torch.Tensor (a NumPy array,
    a list), with the conversion to use."""
    for name, x in tensors.items():
        if not isinstance(x, torch.Tensor):
            raise TypeError(
                f"{op}: {name} must be a torch.Tensor, got {type(x).__module__}.{type(x).__name__}; "
                "convert it with torch.as_tensor(...)"
            )


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_positive_std(std: torch.Tensor) -> None:
    # A data-dependent check: skipped while torch.compile traces (it would break the graph) and for
    # accelerator tensors (reading the values back would stall the device queue once per call, every
    # sampler step; CUDA-graph capture refuses it). CPU tensors, where the check is free, always get it.
    if torch.compiler.is_compiling() or std.device.type != "cpu":
        return
    bad = ~(torch.isfinite(std) & (std > 0))
    if bool(bad.any()):
        first = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"gaussian_logprob: std must be positive and finite, got {float(std[first])} at index {first} "
            "(a deterministic step has no density: leave it out, as rlwg.diffusion.transition_log_prob does)"
        )


def _valid_depth(d: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(d) & (d > 0)


def dtri_counts(
    depth_src: torch.Tensor,
    depth_tgt: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    K_src: torch.Tensor,
    K_tgt: torch.Tensor,
    *,
    gamma: float = DTRI_DEFAULTS["gamma"],
    min_depth: float = DTRI_DEFAULTS["min_depth"],
    sampling: str = DTRI_DEFAULTS["sampling"],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth temporal reprojection inlier and valid counts per pair (docs/conventions.md, DTRI).

    Args:
        depth_src, depth_tgt: ``(N, H, W)`` z-depths; ``<= 0``, NaN or inf mark invalid pixels.
        R, t: ``(N, 3, 3)``, ``(N, 3)`` carrying camera-src points into camera-tgt.
        K_src, K_tgt: ``(N, 3, 3)`` intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (skew ignored).

    Returns:
        ``(inliers, valid)``, two int64 tensors of shape ``(N,)``.
    """
    check_dtri_inputs(depth_src, depth_tgt, R, t, K_src, K_tgt, sampling, gamma, min_depth)
    N, H, W = depth_src.shape
    f = _opmath(depth_src, depth_tgt, R, t, K_src, K_tgt)
    dev = depth_src.device
    d = depth_src.to(f)  # (N, H, W)
    D = depth_tgt.to(f)  # (N, H, W)
    R, t, K_src, K_tgt = R.to(f), t.to(f), K_src.to(f), K_tgt.to(f)
    col = lambda a: a[:, None, None]  # (N,) -> (N, 1, 1)
    fx, fy, cx, cy = (col(K_src[:, 0, 0]), col(K_src[:, 1, 1]), col(K_src[:, 0, 2]), col(K_src[:, 1, 2]))
    j = torch.arange(W, device=dev, dtype=f)[None, None, :]  # (1, 1, W) column = u
    i = torch.arange(H, device=dev, dtype=f)[None, :, None]  # (1, H, 1) row = v
    X = (j - cx) / fx * d  # (N, H, W)
    Y = (i - cy) / fy * d  # (N, H, W)
    Z = d  # (N, H, W)
    r = lambda a, b: col(R[:, a, b])
    Xt = r(0, 0) * X + r(0, 1) * Y + r(0, 2) * Z + col(t[:, 0])  # (N, H, W)
    Yt = r(1, 0) * X + r(1, 1) * Y + r(1, 2) * Z + col(t[:, 1])  # (N, H, W)
    z = r(2, 0) * X + r(2, 1) * Y + r(2, 2) * Z + col(t[:, 2])  # (N, H, W) expected depth z'
    u = col(K_tgt[:, 0, 0]) * (Xt / z) + col(K_tgt[:, 0, 2])  # (N, H, W)
    v = col(K_tgt[:, 1, 1]) * (Yt / z) + col(K_tgt[:, 1, 2])  # (N, H, W)
    ok = _valid_depth(d) & (z > min_depth)  # (N, H, W)
    flat = D.reshape(N, H * W)  # (N, H*W)
    if sampling == "nearest":
        uf, vf = torch.floor(u + 0.5), torch.floor(v + 0.5)  # (N, H, W)
        ok &= (uf >= 0) & (uf < W) & (vf >= 0) & (vf < H)
        idx = torch.where(ok, vf * W + uf, torch.zeros_like(uf)).long()  # (N, H, W)
        s = torch.gather(flat, 1, idx.reshape(N, H * W)).reshape(N, H, W)  # (N, H, W) sampled depth
        ok &= _valid_depth(s)
    else:
        u0, v0 = torch.floor(u), torch.floor(v)  # (N, H, W)
        ok &= (u0 >= 0) & (u0 + 1 < W) & (v0 >= 0) & (v0 + 1 < H)
        au, av = u - u0, v - v0  # (N, H, W) bilinear weights of the +1 neighbours
        base = torch.where(ok, v0 * W + u0, torch.zeros_like(u0)).long().reshape(N, H * W)  # (N, H*W)
        taps = [torch.gather(flat, 1, base + o).reshape(N, H, W) for o in (0, 1, W, W + 1)]
        for tap in taps:
            ok &= _valid_depth(tap)
        top = taps[0] + au * (taps[1] - taps[0])  # (N, H, W)
        bottom = taps[2] + au * (taps[3] - taps[2])  # (N, H, W)
        s = top + av * (bottom - top)  # (N, H, W)
    inlier = ok & (torch.abs(s - z) / z < gamma)  # (N, H, W)
    return inlier.sum((1, 2)), ok.sum((1, 2))


def check_dtri_options(gamma, min_depth, sampling, who: str) -> None:
    """Raise a ValueError naming ``who`` unless ``gamma`` is a finite number > 0, ``min_depth`` a finite
    number >= 0 and ``sampling`` one of :data:`SAMPLING_MODES`: the one check of DTRI's options, called where
    they enter (``dtri_counts``, and the metric and reward classes when built)."""
    if not (_finite_number(gamma) and gamma > 0):
        raise ValueError(
            f"{who}: gamma must be a finite number > 0 (a relative depth tolerance, e.g. 0.03), got {gamma!r}"
        )
    if not (_finite_number(min_depth) and min_depth >= 0):
        raise ValueError(f"{who}: min_depth must be a finite number >= 0 metres, got {min_depth!r}")
    if sampling not in SAMPLING_MODES:
        raise ValueError(f"{who}: sampling must be one of {SAMPLING_MODES}, got {sampling!r}")


def check_dtri_inputs(depth_src, depth_tgt, R, t, K_src, K_tgt, sampling, gamma, min_depth) -> None:
    """Raise a ValueError naming the first argument whose shape, dtype, device or value is off."""
    check_tensors("dtri_counts", depth_src=depth_src, depth_tgt=depth_tgt, R=R, t=t, K_src=K_src, K_tgt=K_tgt)
    check_dtri_options(gamma, min_depth, sampling, "dtri_counts")
    if depth_src.dim() != 3:
        raise ValueError(f"dtri_counts: depth_src must be (N, H, W), got shape {tuple(depth_src.shape)}")
    N = depth_src.shape[0]
    expected = {
        "depth_tgt": (depth_tgt, tuple(depth_src.shape)),
        "R": (R, (N, 3, 3)),
        "t": (t, (N, 3)),
        "K_src": (K_src, (N, 3, 3)),
        "K_tgt": (K_tgt, (N, 3, 3)),
    }
    for name, (x, shape) in expected.items():
        if tuple(x.shape) != shape:
            raise ValueError(
                f"dtri_counts: {name} must have shape {shape} to match depth_src {tuple(depth_src.shape)}, "
                f"got {tuple(x.shape)}"
            )
    for name, x in {"depth_src": depth_src, "depth_tgt": depth_tgt, "R": R, "t": t, "K_src": K_src,
                    "K_tgt": K_tgt}.items():  # fmt: skip
        if not x.is_floating_point():
            raise ValueError(f"dtri_counts: {name} must be a floating-point tensor, got {x.dtype}")
        if x.device != depth_src.device:
            raise ValueError(f"dtri_counts: {name} is on {x.device} but depth_src on {depth_src.device}")


def so3_geodesic(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle in ``[0, pi]`` of ``R1 @ R2^T``, ``(..., 3, 3)`` each, broadcast on batch dims.

    ``atan2(||w||, (tr - 1) / 2)`` with ``w`` the axis (antisymmetric) part keeps full float32
    accuracy near 0 and pi, where a clamped ``acos`` of the trace loses about 1e-3 rad.
    """
    check_so3_inputs(R1, R2)
    f = torch.promote_types(_opmath(R1, R2), torch.promote_types(R1.dtype, R2.dtype))
    M = R1.to(f) @ R2.to(f).transpose(-1, -2)  # (..., 3, 3)
    w = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    s = torch.linalg.vector_norm(w, dim=-1) * 0.5  # (...,) sin(theta)
    c = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5  # (...,) cos(theta)
    return torch.atan2(s, c)


def check_so3_inputs(R1: torch.Tensor, R2: torch.Tensor) -> None:
    check_tensors("so3_geodesic", R1=R1, R2=R2)
    for name, x in (("R1", R1), ("R2", R2)):
        if x.dim() < 2 or tuple(x.shape[-2:]) != (3, 3):
            raise ValueError(f"so3_geodesic: {name} must be (..., 3, 3), got shape {tuple(x.shape)}")
        if not x.is_floating_point():
            raise ValueError(f"so3_geodesic: {name} must be a floating-point tensor, got {x.dtype}")
    if R1.device != R2.device:
        raise ValueError(f"so3_geodesic: R1 is on {R1.device} but R2 on {R2.device}")
    try:
        torch.broadcast_shapes(R1.shape[:-2], R2.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"so3_geodesic: batch dims of R1 {tuple(R1.shape[:-2])} and R2 {tuple(R2.shape[:-2])} "
            "do not broadcast"
        ) from None


def sum_sq_diff(x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Per-sample ``sum_e (x - mean)^2`` over the non-batch dims, ``(B, ...) -> (B,)``, in fp32 or fp64."""
    f = _opmath(x, mean)
    d = x.to(f) - mean.to(f)  # (B, ...)
    return (d * d).reshape(x.shape[0], math.prod(x.shape[1:])).sum(1)  # (B,)


def logprob_from_sum_sq_diff(s2: torch.Tensor, std: torch.Tensor, numel: int, reduction: str) -> torch.Tensor:
    """``log N(x; mean, std^2)`` summed (or averaged) over ``numel`` elements from ``s2 = sum (x - mean)^2``.

    ``log p = -s2 / (2 std^2) - numel * (log std + log(2 pi) / 2)``, the Gaussian policy density of
    each SDE step (paper sec. 3.3, eqs. 12-14).
    """
    lp = -s2 / (2.0 * std * std) - numel * (torch.log(std) + _HALF_LOG_2PI)  # (B,)
    return lp / numel if reduction == "mean" else lp


def std_as_batch(std, batch: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Validate ``std`` (a positive scalar or a ``(B,)`` tensor) and return it as ``(B,)`` of ``dtype``."""
    if not isinstance(std, (torch.Tensor, int, float)) or isinstance(std, bool):
        check_tensors("gaussian_logprob", std=std)
    if isinstance(std, torch.Tensor):
        if std.dim() == 0:
            std = std.reshape(1)
        if std.dim() != 1 or std.shape[0] not in (1, batch):
            raise ValueError(
                f"gaussian_logprob: std must be a scalar or ({batch},), got shape {tuple(std.shape)}"
            )
        if std.device != device:
            raise ValueError(f"gaussian_logprob: std is on {std.device} but x on {device}")
        _check_positive_std(std)
        return std.to(dtype).expand(batch)
    std = float(std)
    if not (math.isfinite(std) and std > 0):
        raise ValueError(f"gaussian_logprob: std must be positive and finite, got {std}")
    return torch.full((batch,), std, dtype=dtype, device=device)


def check_logprob_inputs(x: torch.Tensor, mean: torch.Tensor, reduction: str) -> None:
    check_tensors("gaussian_logprob", x=x, mean=mean)
    if reduction not in REDUCTIONS:
        raise ValueError(f"gaussian_logprob: reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if x.dim() < 1:
        raise ValueError("gaussian_logprob: x must have a leading batch dim (B, ...), got a 0-dim tensor")
    if math.prod(x.shape[1:]) == 0:
        raise ValueError(
            f"gaussian_logprob: each sample must hold at least one element, got shape {tuple(x.shape)}"
        )
    if x.shape != mean.shape:
        raise ValueError(
            f"gaussian_logprob: x {tuple(x.shape)} and mean {tuple(mean.shape)} must have the same shape"
        )
    if not (x.is_floating_point() and mean.is_floating_point()):
        raise ValueError(f"gaussian_logprob: x and mean must be floating point, got {x.dtype}, {mean.dtype}")
    if x.device != mean.device:
        raise ValueError(f"gaussian_logprob: x is on {x.device} but mean on {mean.device}")


def gaussian_logprob(x: torch.Tensor, mean: torch.Tensor, std, *, reduction: str = "mean") -> torch.Tensor:
    """Per-sample log-density of ``x`` under ``N(mean, std^2)``, ``(B, ...) -> (B,)``, differentiable.

    ``std`` is a positive scalar or ``(B,)``; ``reduction`` averages (``"mean"``) or sums over the
    non-batch dims. Accumulation is float32 (float64 for float64 inputs).
    """
    check_logprob_inputs(x, mean, reduction)
    s2 = sum_sq_diff(x, mean)  # (B,)
    std_b = std_as_batch(std, x.shape[0], s2.dtype, x.device)  # (B,)
    return logprob_from_sum_sq_diff(s2, std_b, math.prod(x.shape[1:]), reduction)
