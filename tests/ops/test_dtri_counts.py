"""dtri_counts against a float64 NumPy per-pixel oracle, real rendered geometry and edge cases."""

import math

import numpy as np
import pytest
import torch
from _ops_helpers import intrinsics, needs_ext, random_case, rodrigues

from rlwg.ops import reference


def oracle(ds, dt, R, t, Ks, Kt, gamma=0.03, min_depth=1e-3, sampling="nearest"):
    """Naive float64 NumPy loop over pixels, written from docs/conventions.md (DTRI), in matrix form."""
    ds, dt = ds.double().numpy(), dt.double().numpy()
    R, t, Ks, Kt = R.double().numpy(), t.double().numpy(), Ks.double().numpy(), Kt.double().numpy()
    N, H, W = ds.shape
    ok = lambda d: bool(np.isfinite(d) and d > 0)
    inl, val = np.zeros(N, np.int64), np.zeros(N, np.int64)
    for n in range(N):
        Kinv = np.linalg.inv(Ks[n])
        for i in range(H):
            for j in range(W):
                d = ds[n, i, j]
                if not ok(d):
                    continue
                X = d * (Kinv @ np.array([j, i, 1.0]))
                Xt = R[n] @ X + t[n]
                z = Xt[2]
                if not z > min_depth:
                    continue
                u, v = Kt[n, 0, 0] * Xt[0] / z + Kt[n, 0, 2], Kt[n, 1, 1] * Xt[1] / z + Kt[n, 1, 2]
                if sampling == "nearest":
                    c, r = math.floor(u + 0.5), math.floor(v + 0.5)
                    if not (0 <= c < W and 0 <= r < H) or not ok(dt[n, r, c]):
                        continue
                    s = dt[n, r, c]
                else:
                    c, r = math.floor(u), math.floor(v)
                    if not (0 <= c and c + 1 < W and 0 <= r and r + 1 < H):
                        continue
                    q = dt[n, r : r + 2, c : c + 2]
                    if not all(ok(e) for e in q.ravel()):
                        continue
                    a, b = u - c, v - r
                    s = (1 - b) * ((1 - a) * q[0, 0] + a * q[0, 1]) + b * ((1 - a) * q[1, 0] + a * q[1, 1])
                val[n] += 1
                inl[n] += abs(s - z) / z < gamma
    return torch.from_numpy(inl), torch.from_numpy(val)


def close_counts(got, want, slack=1e-3):
    """float32 and float64 may round one near-boundary pixel differently; nothing more."""
    for g, w in zip(got, want):
        assert g.dtype == torch.int64
        assert torch.all((g - w).abs() <= 1 + slack * w), (g, w)


@pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
@pytest.mark.parametrize("shape", [(1, 7, 9), (3, 16, 13), (2, 24, 31)])
def test_matches_float64_oracle(impl, shape, sampling, poison):
    gen = torch.Generator().manual_seed(hash(shape) % 1000 + len(sampling))
    case = random_case(*shape, gen)
    want = oracle(*case, gamma=0.02, sampling=sampling)
    assert want[1].min() > 0  # the case exercises valid pixels
    got64 = impl.dtri_counts(*case, gamma=0.02, sampling=sampling)
    assert torch.equal(got64[0], want[0]) and torch.equal(got64[1], want[1])
    got32 = impl.dtri_counts(*(x.float() for x in case), gamma=0.02, sampling=sampling)
    close_counts(got32, want)


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
def test_extension_equals_reference_in_float32_arithmetic(dtype, sampling, poison):
    import rlwg.ops as ops

    gen = torch.Generator().manual_seed(3)
    ds, dt, R, t, Ks, Kt = random_case(4, 40, 56, gen)
    ds, dt = ds.to(dtype), dt.to(dtype)
    R, t, Ks, Kt = R.float(), t.float(), Ks.float(), Kt.float()
    got = ops.dtri_counts(ds, dt, R, t, Ks, Kt, sampling=sampling)
    want = reference.dtri_counts(ds, dt, R, t, Ks, Kt, sampling=sampling)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


# ---- real geometry: a ground plane and a box, ray-cast analytically --------------------------------------


def render_depth(R_c, t_c, K, H, W):
    """z-depth of a slanted wall (n . X = 6 in world = camera-0 coordinates) and a box in front of it,
    seen by a camera with pose X_0 = R_c X_c + t_c; rays that miss both (none here) stay at inf."""
    j, i = torch.meshgrid(
        torch.arange(W, dtype=torch.float64), torch.arange(H, dtype=torch.float64), indexing="xy"
    )
    d_cam = torch.stack(
        [(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], torch.ones_like(j)], -1
    )  # (H, W, 3)
    d = d_cam @ R_c.T  # (H, W, 3) world directions; with d_cam's z = 1 the ray parameter is the z-depth
    o = t_c  # (3,) ray origin
    n = torch.tensor([0.25, -0.1, 1.0], dtype=torch.float64)
    wall = (6.0 - n @ o) / (d @ n)  # (H, W)
    lam = torch.where(wall > 0, wall, torch.full_like(wall, math.inf))
    lo = torch.tensor([-0.9, -0.4, 3.0], dtype=torch.float64)
    hi = torch.tensor([0.5, 0.8, 4.2], dtype=torch.float64)
    t1, t2 = (lo - o) / d, (hi - o) / d  # (H, W, 3) slab entry / exit
    near, far = torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)  # (H, W)
    box = (near <= far) & (near > 0)
    return torch.where(box & (near < lam), near, lam)


def test_rendered_scene_true_pose_gives_inliers_perturbed_pose_does_not(impl):
    H, W = 60, 80
    K = intrinsics(1, H, W, f=60.0)[0]
    R_c = rodrigues(torch.tensor([[0.0, 0.06, 0.01]]))[0]  # small yaw and roll
    t_c = torch.tensor([0.1, 0.0, 0.4], dtype=torch.float64)  # forward and right
    D0 = render_depth(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), K, H, W)
    D1 = render_depth(R_c, t_c, K, H, W)
    assert ((D0 > 2.9) & (D0 < 4.3)).float().mean() > 0.1  # the box fills part of the view
    R, t = R_c.T, -R_c.T @ t_c  # carries camera-0 points into camera 1
    Kb = K.expand(1, 3, 3).float()
    args = (D0[None].float(), D1[None].float())
    inl, val = impl.dtri_counts(*args, R[None].float(), t[None].float(), Kb, Kb)
    assert val.item() > 0.7 * H * W
    assert inl.item() / val.item() > 0.95  # all but the box's occlusion edges
    inl_bl, val_bl = impl.dtri_counts(*args, R[None].float(), t[None].float(), Kb, Kb, sampling="bilinear")
    assert inl_bl.item() / val_bl.item() > 0.9  # bilinear also blends across the box's depth edges
    dt = torch.tensor([0.0, 0.0, 0.25], dtype=torch.float64)
    R_yaw = rodrigues(torch.tensor([[0.0, 0.15, 0.0]]))[0]
    for R_bad, t_bad, most in ((R, t + dt, 0.1), (R_yaw @ R, t, 0.5)):
        inl_b, val_b = impl.dtri_counts(*args, R_bad[None].float(), t_bad[None].float(), Kb, Kb)
        assert inl_b.item() / val_b.item() < most


# ---- edge cases ------------------------------------------------------------------------------------------


def test_invalid_and_extreme_geometry(impl, poison):
    N, H, W = 3, 9, 11
    K = intrinsics(N, H, W).float()
    ds = torch.full((N, H, W), 2.0)
    ds[0, 0, :4] = torch.tensor([math.nan, math.inf, -1.0, 0.0])
    dt = ds.clone()
    dt[0, 5, 5] = math.nan
    R = torch.eye(3).expand(N, 3, 3).clone()
    t = torch.zeros(N, 3)
    t[1, 2] = -5.0  # every point ends up behind camera 1
    t[2, 0] = 1e30  # projections absurdly far outside the image
    inl, val = impl.dtri_counts(ds, dt, R, t, K, K)
    want = oracle(ds, dt, R, t, K, K)
    assert torch.equal(inl, want[0]) and torch.equal(val, want[1])
    assert val.tolist() == [H * W - 5, 0, 0]


def test_noncontiguous_inputs_and_empty_batch(impl, poison):
    gen = torch.Generator().manual_seed(5)
    ds, dt, R, t, Ks, Kt = (x.float() for x in random_case(2, 14, 18, gen))
    want = impl.dtri_counts(ds, dt, R, t, Ks, Kt)
    big = torch.zeros(2, 18, 2 * 14)
    big[:, :, ::2] = ds.transpose(1, 2)
    ds_nc = big[:, :, ::2].transpose(1, 2)  # (2, 14, 18), strides (504, 2, 28)
    R_nc = R.transpose(1, 2).contiguous().transpose(1, 2)
    assert not ds_nc.is_contiguous() and not R_nc.is_contiguous()
    got = impl.dtri_counts(ds_nc, dt, R_nc, t, Ks, Kt)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    empty = impl.dtri_counts(ds[:0], dt[:0], R[:0], t[:0], Ks[:0], Kt[:0])
    assert empty[0].shape == (0,) and empty[1].shape == (0,) and empty[0].dtype == torch.int64


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: {**a, "depth_tgt": a["depth_tgt"][:, :-1]}, "depth_tgt must have shape"),
        (lambda a: {**a, "R": a["R"][:, :2]}, "R must have shape"),
        (lambda a: {**a, "t": a["t"].long()}, "floating-point"),
        (lambda a: {**a, "sampling": "cubic"}, "sampling must be one of"),
        (lambda a: {**a, "cuda_kernel": "fast"}, "cuda_kernel must be one of"),
        (lambda a: {**a, "depth_src": a["depth_src"][0]}, r"depth_src must be \(N, H, W\)"),
    ],
)
def test_bad_input_raises_clear_error(change, message):
    import rlwg.ops as ops

    a = dict(
        depth_src=torch.ones(2, 4, 5),
        depth_tgt=torch.ones(2, 4, 5),
        R=torch.eye(3).expand(2, 3, 3),
        t=torch.zeros(2, 3),
        K_src=intrinsics(2, 4, 5).float(),
        K_tgt=intrinsics(2, 4, 5).float(),
    )
    with pytest.raises(ValueError, match=message):
        ops.dtri_counts(**change(a))


@needs_ext
def test_opcheck_and_compile():
    gen = torch.Generator().manual_seed(7)
    ds, dt, R, t, Ks, Kt = (x.float() for x in random_case(2, 10, 12, gen))
    for sampling in ("nearest", "bilinear"):
        torch.library.opcheck(
            torch.ops.rlwg.dtri_counts.default, (ds, dt, R, t, Ks, Kt, 0.03, 1e-3, sampling)
        )
        torch.library.opcheck(
            torch.ops.rlwg.dtri_counts.default, (ds, dt, R, t, Ks, Kt, 0.03, 1e-3, sampling, "tiled")
        )
    with pytest.raises(RuntimeError, match="cuda_kernel must be 'flat', 'tiled' or 'tiled_gather'"):
        torch.ops.rlwg.dtri_counts(ds, dt, R, t, Ks, Kt, 0.03, 1e-3, "nearest", "warp")
    import rlwg.ops as ops

    def ratio(ds, dt, R, t, Ks, Kt):
        inl, val = ops.dtri_counts(ds, dt, R, t, Ks, Kt)
        return inl.float() / val.clamp_min(1).float()

    compiled = torch.compile(ratio, fullgraph=True, backend="aot_eager")
    assert torch.equal(compiled(ds, dt, R, t, Ks, Kt), ratio(ds, dt, R, t, Ks, Kt))
