"""so3_geodesic: float32 accuracy over [0, pi] against float64, broadcasting, gradients, op checks."""

import math

import pytest
import torch
from _ops_helpers import needs_ext, random_rotations, rodrigues

import rlwg.ops as ops

HAS_EXT_OPS = ops.ops.EXTENSION.source is not None


def angle64(R1, R2):
    """float64 oracle: project R1 R2^T onto SO(3) (SVD; the float32-rounded inputs are orthogonal only
    to about 1e-7, which a trace-based acos would turn into 4e-4 rad near 0), then the quaternion angle
    2 atan2(|q_v|, |q_w|) from that exact rotation."""
    U, _, Vh = torch.linalg.svd(R1.double() @ R2.double().transpose(-1, -2))
    M = U @ Vh  # (..., 3, 3) nearest rotation
    tr = M.diagonal(dim1=-2, dim2=-1).sum(-1)
    v = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    # 4 q_w q_v = v and 4 q_w^2 = 1 + tr; near pi the diagonal gives |q_v| better: 4 |q_v|^2 = 3 - tr
    near_pi = torch.atan2(torch.sqrt((3 - tr).clamp_min(0)), torch.sqrt((1 + tr).clamp_min(0)))
    elsewhere = torch.atan2(torch.linalg.vector_norm(v, dim=-1), 1 + tr)
    return 2 * torch.where(tr < 0, near_pi, elsewhere)


def test_accuracy_float32_over_the_whole_range(impl):
    angles = torch.cat(
        [
            torch.tensor(
                [0.0, 1e-6, 1e-5, 1e-4, 1e-3, math.pi - 1e-2, math.pi - 1e-3, math.pi - 1e-4, math.pi]
            ),
            torch.linspace(0, math.pi, 2001, dtype=torch.float64),
        ]
    ).double()
    gen = torch.Generator().manual_seed(11)
    axes = torch.nn.functional.normalize(
        torch.randn(angles.shape[0], 3, generator=gen, dtype=torch.float64), dim=-1
    )
    R2 = random_rotations(angles.shape[0], gen)
    R1 = rodrigues(axes * angles[:, None]) @ R2  # angle(R1 R2^T) = angles exactly in float64
    R1f, R2f = R1.float(), R2.float()
    got = impl.so3_geodesic(R1f, R2f)
    assert got.dtype == torch.float32 and got.shape == angles.shape
    want = angle64(R1f, R2f)  # float64 angle of the float32-rounded matrices actually passed in
    assert (got.double() - want).abs().max() < 2e-6
    assert (got.double() - angles).abs().max() < 2e-6
    assert got.min() >= 0 and got.max() <= math.pi


def test_identical_rotations_give_zero_not_acos_noise(impl):
    R = random_rotations(1000, torch.Generator().manual_seed(2), dtype=torch.float32)
    assert impl.so3_geodesic(R, R).abs().max() < 1e-6


def test_broadcasting_and_dtypes(impl):
    gen = torch.Generator().manual_seed(4)
    R1 = random_rotations(4 * 5, gen).reshape(4, 5, 3, 3)
    R2 = random_rotations(5, gen)
    got = impl.so3_geodesic(R1.float(), R2.float())
    assert got.shape == (4, 5)
    torch.testing.assert_close(got.double(), angle64(R1, R2.expand(4, 5, 3, 3)), atol=2e-6, rtol=0)
    for dtype, tol in ((torch.bfloat16, 3e-2), (torch.float16, 3e-3)):
        low = impl.so3_geodesic(R1.to(dtype), R2.to(dtype))
        assert low.dtype == torch.float32
        torch.testing.assert_close(
            low.double(), angle64(R1.to(dtype), R2.to(dtype).expand(4, 5, 3, 3)), atol=tol, rtol=0
        )
    assert impl.so3_geodesic(R1[:0].float(), R2.float()).shape == (0, 5)


def test_gradcheck_float64(impl):
    gen = torch.Generator().manual_seed(6)
    R1 = random_rotations(6, gen).requires_grad_()
    R2 = random_rotations(6, gen).requires_grad_()
    torch.autograd.gradcheck(impl.so3_geodesic, (R1, R2))
    R2b = random_rotations(1, gen)[0].requires_grad_()  # broadcast (3, 3) against (6, 3, 3)
    torch.autograd.gradcheck(impl.so3_geodesic, (R1, R2b))


def test_gradient_finite_at_zero_and_pi(impl):
    gen = torch.Generator().manual_seed(8)
    R = random_rotations(2, gen)
    flip = rodrigues(torch.tensor([[math.pi, 0.0, 0.0], [0.0, 0.0, math.pi]])) @ R  # angle exactly pi
    for dtype in (torch.float32, torch.float64):
        R1 = torch.cat([R, flip]).to(dtype).requires_grad_()
        R2 = torch.cat([R, R]).to(dtype).requires_grad_()
        impl.so3_geodesic(R1, R2).sum().backward()
        assert torch.isfinite(R1.grad).all() and torch.isfinite(R2.grad).all()


def test_bad_input_raises_clear_error(impl):
    with pytest.raises(ValueError, match=r"must be \(\.\.\., 3, 3\)"):
        impl.so3_geodesic(torch.eye(4), torch.eye(4))
    with pytest.raises(ValueError, match="do not broadcast"):
        impl.so3_geodesic(torch.eye(3).expand(2, 3, 3), torch.eye(3).expand(3, 3, 3))


def _layouts(R: torch.Tensor) -> dict:
    """The same (P, 3, 3) values in the layouts callers hand over, none of them copied to row-major."""
    P = R.shape[0]
    padded = torch.full((P, 4, 4), float("nan"), dtype=R.dtype)
    padded[:, 1:, :3] = R  # rotations of 4x4 poses, behind a NaN row
    every_other = torch.full((2 * P, 3, 3), float("nan"), dtype=R.dtype)
    every_other[::2] = R
    return {
        "row-major": R.contiguous(),
        "column-major": R.transpose(1, 2).contiguous().transpose(1, 2),  # what QR and Fortran give
        "pose slice": padded[:, 1:, :3],
        "every other pair": every_other[::2],
    }


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_strided_inputs_match_float64(impl, dtype, poison):
    gen = torch.Generator().manual_seed(12)
    R1, R2 = random_rotations(301, gen, dtype), random_rotations(301, gen, dtype)
    want = angle64(R1, R2)
    tol = 3e-2 if dtype == torch.bfloat16 else 2e-6
    for (n1, A), (n2, B) in zip(_layouts(R1).items(), list(_layouts(R2).items())[::-1]):
        got = impl.so3_geodesic(A, B)
        assert (got.double() - want).abs().max() < tol, (n1, n2)
    one = impl.so3_geodesic(R1, R2[:1].expand(301, 3, 3))  # stride 0 over the pairs
    assert (one.double() - angle64(R1, R2[:1])).abs().max() < tol


@needs_ext
def test_op_reads_strides_without_a_copy(poison):
    """The compiled op itself (no wrapper reshaping) on every layout, and opcheck on each."""
    gen = torch.Generator().manual_seed(13)
    R1, R2 = random_rotations(65, gen, torch.float32), random_rotations(65, gen, torch.float32)
    want = angle64(R1, R2)
    op = torch.ops.rlwg.so3_geodesic.default
    for name, A in _layouts(R1).items():
        for _, B in _layouts(R2).items():
            assert (op(A, B).double() - want).abs().max() < 2e-6, name
        torch.library.opcheck(op, (A, R2.transpose(1, 2).contiguous().transpose(1, 2)))


@needs_ext
def test_opcheck_and_compile(poison):
    gen = torch.Generator().manual_seed(9)
    R1, R2 = random_rotations(7, gen, torch.float32), random_rotations(7, gen, torch.float32)
    torch.library.opcheck(torch.ops.rlwg.so3_geodesic.default, (R1, R2))
    torch.library.opcheck(
        torch.ops.rlwg.so3_geodesic.default, (R1.double().requires_grad_(), R2.double().requires_grad_())
    )
    import rlwg.ops as ops

    loss = lambda a, b: ops.so3_geodesic(a, b).pow(2).sum()
    compiled = torch.compile(loss, fullgraph=True, backend="aot_eager")
    a, b = R1.clone().requires_grad_(), R2.clone().requires_grad_()
    compiled(a, b).backward()
    a2, b2 = R1.clone().requires_grad_(), R2.clone().requires_grad_()
    loss(a2, b2).backward()
    torch.testing.assert_close(a.grad, a2.grad)
    torch.testing.assert_close(b.grad, b2.grad)


@pytest.mark.parametrize("bad", [float("inf"), float("-inf"), float("nan")])
def test_a_non_finite_entry_anywhere_gives_nan_for_that_pair_only(bad):
    """Every one of the 18 entries of a pair, poisoned in turn: that pair's angle is NaN (an inf can
    otherwise leave a finite atan2), every other pair's equals the clean float64 angle. Checked on the
    public op and, where the extension is loaded, on its raw kernel (which decides this in registers)."""
    gen = torch.Generator().manual_seed(5)
    R1, R2 = random_rotations(18, gen).float(), random_rotations(18, gen).float()
    A, B = R1.clone(), R2.clone()
    for i in range(18):
        (A if i < 9 else B)[i].view(-1)[i % 9] = bad
    ref = angle64(R1, R2)
    fns = [ops.so3_geodesic] + ([torch.ops.rlwg.so3_geodesic] if HAS_EXT_OPS else [])
    for fn in fns:
        got = fn(A, B)
        assert got.isnan().all(), (fn, got)
        clean = fn(torch.cat([A, R1]), torch.cat([B, R2]))[18:]
        assert torch.allclose(clean.double(), ref, atol=2e-6), fn
