"""gaussian_logprob: float64 reference, dtypes, gradients, determinism, op checks."""

import math

import pytest
import torch
from _ops_helpers import needs_ext


def logprob64(x, mean, std, reduction):
    """Elementwise float64 Gaussian log-density, reduced over the non-batch dims."""
    x, mean = x.double(), mean.double()
    std = torch.as_tensor(std, dtype=torch.float64).reshape(-1, *([1] * (x.dim() - 1)))
    lp = -0.5 * ((x - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)
    lp = lp.reshape(x.shape[0], -1)
    return lp.mean(1) if reduction == "mean" else lp.sum(1)


SHAPES = [(1, 1), (3, 7), (2, 4, 5, 6), (4, 3, 129, 17), (2, 16, 1, 40, 33)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_matches_float64(impl, shape, reduction, poison):
    gen = torch.Generator().manual_seed(len(shape) * 7 + shape[-1])
    x = torch.randn(shape, generator=gen)
    mean = x + 0.3 * torch.randn(shape, generator=gen)
    for std in (0.3, torch.rand(shape[0], generator=gen) + 0.1):
        got = impl.gaussian_logprob(x, mean, std, reduction=reduction)
        assert got.dtype == torch.float32 and got.shape == (shape[0],)
        torch.testing.assert_close(got.double(), logprob64(x, mean, std, reduction), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_inputs_accumulate_in_fp32(impl, dtype):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(3, 64, 1000, generator=gen).to(dtype)
    mean = (x.float() + 0.1 * torch.randn(3, 64, 1000, generator=gen)).to(dtype)
    got = impl.gaussian_logprob(x, mean, 0.1, reduction="sum")
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), logprob64(x, mean, 0.1, "sum"), rtol=1e-5, atol=1e-2)


def test_gradients_match_float64_autograd(impl):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(3, 5, 40, generator=gen)
    mean = torch.randn(3, 5, 40, generator=gen)
    std = torch.rand(3, generator=gen) + 0.2
    w = torch.randn(3, generator=gen)
    leaves = [t.clone().requires_grad_() for t in (x, mean, std)]
    (impl.gaussian_logprob(*leaves, reduction="mean") * w).sum().backward()
    leaves64 = [t.double().requires_grad_() for t in (x, mean, std)]
    (logprob64(*leaves64, "mean") * w.double()).sum().backward()
    for a, b in zip(leaves, leaves64):
        torch.testing.assert_close(a.grad.double(), b.grad, rtol=1e-5, atol=1e-6)
    # the GRPO case: only the policy mean needs a gradient, in bf16
    m16 = mean.bfloat16().requires_grad_()
    impl.gaussian_logprob(x.bfloat16(), m16, 0.5).sum().backward()
    m64 = mean.bfloat16().double().requires_grad_()
    logprob64(x.bfloat16(), m64, 0.5, "mean").sum().backward()
    assert m16.grad.dtype == torch.bfloat16
    torch.testing.assert_close(m16.grad.double(), m64.grad, rtol=1e-2, atol=1e-6)


def test_gradcheck_float64(impl):
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(2, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    mean = torch.randn(2, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    std = (torch.rand(2, generator=gen, dtype=torch.float64) + 0.5).requires_grad_()
    for reduction in ("mean", "sum"):
        torch.autograd.gradcheck(
            lambda a, b, s, r=reduction: impl.gaussian_logprob(a, b, s, reduction=r), (x, mean, std)
        )


@needs_ext
@pytest.mark.parametrize("average", [True, False])
def test_both_gradients_in_one_op_match_float64(average, poison):
    """gaussian_logprob_grads writes d/dx and d/dmean in one pass; against the float64 formula, with
    the stride-0 upstream gradient autograd hands over after a .sum()."""
    gen = torch.Generator().manual_seed(7)
    for dtype, tol in ((torch.float32, 1e-6), (torch.float64, 1e-12), (torch.bfloat16, 1e-2)):
        x = torch.randn(3, 5, 41, generator=gen).to(dtype)
        mean = torch.randn(3, 5, 41, generator=gen).to(dtype)
        std = torch.rand(3, generator=gen, dtype=torch.float64) + 0.3
        acc = torch.float64 if dtype == torch.float64 else torch.float32
        for grad in (torch.randn(3, generator=gen, dtype=acc), torch.randn(1, dtype=acc).expand(3)):
            gx, gm = torch.ops.rlwg.gaussian_logprob_grads(grad, x, mean, std.to(acc), average)
            assert gx.dtype == gm.dtype == dtype and gx.shape == gm.shape == x.shape
            k = grad.double() / std**2 / (5 * 41 if average else 1)  # (3,)
            want = k[:, None, None] * (x.double() - mean.double())
            torch.testing.assert_close(gm.double(), want, rtol=tol, atol=1e-6 * (dtype != torch.float64))
            torch.testing.assert_close(gx.double(), -want, rtol=tol, atol=1e-6 * (dtype != torch.float64))
    torch.library.opcheck(
        torch.ops.rlwg.gaussian_logprob_grads.default,
        (torch.randn(3, generator=gen), x.float(), mean.float(), std.float(), average),
    )


def test_deterministic_across_runs_and_thread_counts(impl):
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 300_000, generator=gen)
    mean = torch.randn(2, 300_000, generator=gen)
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, threads, 1):
            torch.set_num_threads(n)
            outs.append(impl.gaussian_logprob(x, mean, 0.7, reduction="sum"))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(outs[0], o) for o in outs)


def test_noncontiguous_and_mixed_dtype_inputs(impl):
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(4, 6, 10, generator=gen).transpose(1, 2)  # (4, 10, 6), not contiguous
    mean = torch.randn(4, 10, 6, generator=gen, dtype=torch.float64)
    got = impl.gaussian_logprob(x, mean, 0.9)
    torch.testing.assert_close(got.double(), logprob64(x, mean, 0.9, "mean"), rtol=1e-6, atol=1e-6)
    assert impl.gaussian_logprob(x[:0], mean[:0], 0.9).shape == (0,)


@pytest.mark.parametrize(
    "args, kwargs, message",
    [
        ((torch.zeros(2, 3), torch.zeros(2, 4), 1.0), {}, "must have the same shape"),
        ((torch.zeros(2, 3), torch.zeros(2, 3), 0.0), {}, "std must be positive"),
        ((torch.zeros(2, 3), torch.zeros(2, 3), torch.ones(3)), {}, r"std must be a scalar or \(2,\)"),
        ((torch.zeros(2, 3), torch.zeros(2, 3), 1.0), {"reduction": "max"}, "reduction must be one of"),
        ((torch.zeros(2, 0), torch.zeros(2, 0), 1.0), {}, "at least one element"),
        ((torch.zeros(()), torch.zeros(()), 1.0), {}, "leading batch dim"),
    ],
)
def test_bad_input_raises_clear_error(impl, args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        impl.gaussian_logprob(*args, **kwargs)


@needs_ext
def test_opcheck_and_compile(poison):
    gen = torch.Generator().manual_seed(6)
    x, mean = torch.randn(3, 50, generator=gen), torch.randn(3, 50, generator=gen)
    op, bwd = torch.ops.rlwg.gaussian_logprob.default, torch.ops.rlwg.gaussian_logprob_backward.default
    std = torch.rand(3, generator=gen) + 0.5
    torch.library.opcheck(op, (x, mean, std, True))
    torch.library.opcheck(
        op,
        (x.double().requires_grad_(), mean.double().requires_grad_(), std.double().requires_grad_(), False),
    )
    torch.library.opcheck(op, (x.bfloat16(), mean.bfloat16().requires_grad_(), std, True))
    torch.library.opcheck(bwd, (torch.randn(3, generator=gen), x, mean, std, True, -1.0))
    import rlwg.ops as ops

    def ratio_loss(x, mean, old, adv):
        return -(torch.exp(ops.gaussian_logprob(x, mean, 0.3) - old) * adv).mean()

    compiled = torch.compile(ratio_loss, fullgraph=True, backend="aot_eager")
    old, adv = torch.randn(3, generator=gen), torch.randn(3, generator=gen)
    m1, m2 = mean.clone().requires_grad_(), mean.clone().requires_grad_()
    torch.testing.assert_close(compiled(x, m1, old, adv), ratio_loss(x, m2, old, adv))
    compiled(x, m1, old, adv).backward()
    ratio_loss(x, m2, old, adv).backward()
    torch.testing.assert_close(m1.grad, m2.grad)
