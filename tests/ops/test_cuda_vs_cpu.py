"""The CUDA kernels agree with the CPU kernels (and are deterministic); run where a GPU is present."""

import pytest
import torch
from _ops_helpers import needs_cuda_ext, random_case, random_rotations

import rlwg.ops as ops

pytestmark = [pytest.mark.gpu, needs_cuda_ext]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64])
@pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
@pytest.mark.parametrize("kernel", ["flat", "tiled", "tiled_gather"])
def test_dtri_counts(dtype, sampling, kernel, poison):
    gen = torch.Generator().manual_seed(21)
    ds, dt, R, t, Ks, Kt = random_case(5, 67, 91, gen)  # H, W not multiples of the 32 x 32 tile
    cpu = [ds.to(dtype), dt.to(dtype), R.float(), t.float(), Ks.float(), Kt.float()]
    want = ops.dtri_counts(*cpu, sampling=sampling)
    got = ops.dtri_counts(*(x.cuda() for x in cpu), sampling=sampling, cuda_kernel=kernel)
    assert got[0].is_cuda and got[0].dtype == torch.int64
    assert torch.equal(got[0].cpu(), want[0]) and torch.equal(got[1].cpu(), want[1])
    nc = [x.cuda().transpose(1, 2).contiguous().transpose(1, 2) for x in cpu[:2]] + [
        x.cuda() for x in cpu[2:]
    ]
    got_nc = ops.dtri_counts(*nc, sampling=sampling, cuda_kernel=kernel)
    assert torch.equal(got_nc[0].cpu(), want[0]) and torch.equal(got_nc[1].cpu(), want[1])
    empty = ops.dtri_counts(*(x[:0].cuda() for x in cpu), cuda_kernel=kernel)
    assert empty[0].shape == (0,)


@pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
def test_dtri_tiled_footprints_staged_and_too_large(sampling, poison):
    """Small motion keeps each tile's target footprint in shared memory; a large sideways move with
    random depths spreads it beyond the buffer (direct gathers); empty tiles (all points behind the
    camera) stage nothing. The tiled kernel must count like the CPU in all three."""
    gen = torch.Generator().manual_seed(26)
    ds, dt, R, t, Ks, Kt = (x.float() for x in random_case(4, 130, 300, gen))
    t[1] = torch.tensor([1.5, 0.2, 0.0])  # parallax 200+ px: footprints far over 4608 elements
    t[2, 2] = -10.0  # behind the camera: no tap anywhere
    want = ops.dtri_counts(ds, dt, R, t, Ks, Kt, sampling=sampling)
    assert want[1][0] > 0 and want[1][1] > 0 and want[1][2] == 0
    args = [x.cuda() for x in (ds, dt, R, t, Ks, Kt)]
    for kernel in ("flat", "tiled", "tiled_gather"):
        got = ops.dtri_counts(*args, sampling=sampling, cuda_kernel=kernel)
        assert torch.equal(got[0].cpu(), want[0]) and torch.equal(got[1].cpu(), want[1]), kernel


def test_so3_geodesic(poison):
    gen = torch.Generator().manual_seed(22)
    for dtype in (torch.float32, torch.float64, torch.bfloat16):
        R1, R2 = random_rotations(10_001, gen, dtype), random_rotations(10_001, gen, dtype)
        want = ops.so3_geodesic(R1, R2)
        got = ops.so3_geodesic(R1.cuda(), R2.cuda())
        torch.testing.assert_close(got.cpu(), want, atol=1e-6, rtol=0)
        # the layouts the kernel reads through strides: column-major (staged), sliced and broadcast
        col = R1.cuda().transpose(1, 2).contiguous().transpose(1, 2)
        got_col = torch.ops.rlwg.so3_geodesic(col, R2.cuda().transpose(1, 2).contiguous().transpose(1, 2))
        torch.testing.assert_close(got_col.cpu(), want, atol=1e-6, rtol=0)
        big = torch.zeros(10_001, 4, 4, dtype=dtype, device="cuda")
        big[:, 1:, :3] = R1.cuda()
        got_sl = torch.ops.rlwg.so3_geodesic(big[:, 1:, :3], R2.cuda())
        torch.testing.assert_close(got_sl.cpu(), want, atol=1e-6, rtol=0)
        one = R2[:1].cuda().expand(10_001, 3, 3)
        torch.testing.assert_close(
            torch.ops.rlwg.so3_geodesic(R1.cuda(), one).cpu(), ops.so3_geodesic(R1, R2[:1]), atol=1e-6, rtol=0
        )
    a = random_rotations(6, gen).cuda().requires_grad_()
    b = random_rotations(6, gen).cuda().requires_grad_()
    torch.autograd.gradcheck(ops.so3_geodesic, (a, b))
    torch.library.opcheck(torch.ops.rlwg.so3_geodesic.default, (a.float().detach(), b.float().detach()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
@pytest.mark.parametrize("shape", [(3, 7), (8, 16, 4, 22, 40), (2, 1_000_003)])
def test_gaussian_logprob(dtype, shape, poison):
    gen = torch.Generator().manual_seed(23)
    x = torch.randn(shape, generator=gen).to(dtype)
    mean = (x.float() + 0.2 * torch.randn(shape, generator=gen)).to(dtype)
    std = torch.rand(shape[0], generator=gen) + 0.1
    want = ops.gaussian_logprob(x, mean, std, reduction="sum")
    xc, mc = x.cuda(), mean.cuda().requires_grad_()
    got = ops.gaussian_logprob(xc, mc, std.cuda(), reduction="sum")
    torch.testing.assert_close(got.cpu(), want, rtol=3e-5, atol=1e-3)  # fp32 sums of 1e6 terms, two orders
    again = ops.gaussian_logprob(xc, mc, std.cuda(), reduction="sum")
    assert torch.equal(got, again)  # deterministic: fixed-order partials, no float atomics
    got.sum().backward()
    mean_cpu = mean.clone().requires_grad_()
    ops.gaussian_logprob(x, mean_cpu, std, reduction="sum").sum().backward()
    torch.testing.assert_close(
        mc.grad.cpu(), mean_cpu.grad, rtol=1e-2 if dtype == torch.bfloat16 else 1e-5, atol=1e-5
    )


def test_gaussian_logprob_gradcheck_and_opcheck():
    gen = torch.Generator().manual_seed(24)
    x = torch.randn(2, 3, 5, generator=gen, dtype=torch.float64).cuda().requires_grad_()
    m = torch.randn(2, 3, 5, generator=gen, dtype=torch.float64).cuda().requires_grad_()
    s = (torch.rand(2, generator=gen, dtype=torch.float64) + 0.5).cuda().requires_grad_()
    torch.autograd.gradcheck(lambda a, b, c: ops.gaussian_logprob(a, b, c), (x, m, s))
    sf = s.detach().float()
    op, bwd = torch.ops.rlwg.gaussian_logprob.default, torch.ops.rlwg.gaussian_logprob_backward.default
    torch.library.opcheck(op, (x.float().detach(), m.float().detach().requires_grad_(), sf, True))
    torch.library.opcheck(
        bwd, (torch.randn(2).cuda(), x.bfloat16().detach(), m.bfloat16().detach(), sf, False, 1.0)
    )
    grads = torch.ops.rlwg.gaussian_logprob_grads.default
    torch.library.opcheck(grads, (torch.randn(2).cuda(), x.float().detach(), m.float().detach(), sf, True))
    g = torch.randn(1).cuda().expand(2)  # autograd's stride-0 upstream gradient
    gx, gm = grads(g, x.detach(), m.detach(), s.detach(), False)
    want = g.double()[:, None, None] * (x - m).detach() / s.detach()[:, None, None] ** 2
    torch.testing.assert_close(gm, want, rtol=1e-12, atol=0)
    torch.testing.assert_close(gx, -want, rtol=1e-12, atol=0)


def test_compile_fullgraph_inductor():
    gen = torch.Generator().manual_seed(25)
    x = torch.randn(4, 4096, generator=gen).cuda()
    m = torch.randn(4, 4096, generator=gen).cuda().requires_grad_()
    R = random_rotations(4, gen, torch.float32).cuda()

    def f(x, m, R):
        return ops.gaussian_logprob(x, m, 0.5).sum() + ops.so3_geodesic(R, R.flip(0)).sum()

    compiled = torch.compile(f, fullgraph=True)
    torch.testing.assert_close(compiled(x, m, R), f(x, m, R))
