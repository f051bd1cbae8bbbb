"""``rlwg.geometry`` against roma and kornia: accuracy (float32 against a float64 reference) and speed.

Each row is one operation at the batch size the library uses it at (CPU, float32, ``--threads``
torch threads); the reference of each is independent of all three implementations:

- Euler -> matrix (docs/conventions.md: ``R_y(yaw) R_x(pitch) R_z(roll)``): the product of the three
  elementary rotation matrices in float64; roma: ``euler_to_rotmat("YXZ", (yaw, pitch, roll))``
  (intrinsic axes).
- matrix -> Euler: the float64 angles the matrices were built from (``|pitch| < 1.5``, away from
  gimbal lock); roma: ``rotmat_to_euler("YXZ", R)``.
- Umeyama similarity of 13 noise-free trajectory points: the known ``(s, R, t)``; roma:
  ``rigid_points_registration(..., compute_scaling=True)``.
- SE(3) compose and invert: float64 4 x 4 homogeneous matrix products; roma: ``roma.Rigid``.
- Back-projection of z-depth: the float64 pinhole formula; kornia: ``depth_to_3d_v2``.

Error = max absolute difference to the reference (radians for angles, metres for points); time =
median of ``torch.utils.benchmark``'s ``blocked_autorange``. Prints a table and writes JSON.

    python benchmarks/geometry_libs.py --json benchmarks/results/geometry_libs.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform

import torch
import torch.utils.benchmark as benchmark

from rlwg.geometry import backproject, compose, euler_to_matrix, invert, matrix_to_euler, umeyama
from rlwg.text_tables import print_table


def _elementary(roll, pitch, yaw):
    """``R_y(yaw) R_x(pitch) R_z(roll)`` as three explicit float64 matrices multiplied."""

    def rot(axis, a):
        c, s = torch.cos(a), torch.sin(a)
        one, zero = torch.ones_like(a), torch.zeros_like(a)
        rows = {
            "x": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
            "y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
            "z": ((c, -s, zero), (s, c, zero), (zero, zero, one)),
        }[axis]
        return torch.stack([torch.stack(r, -1) for r in rows], -2)

    return rot("y", yaw) @ rot("x", pitch) @ rot("z", roll)


def _ms(fn, min_run_time: float) -> float:
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    return timer.blocked_autorange(min_run_time=min_run_time).median * 1e3


def cases(n: int, seed: int = 0):
    """``(operation, size, reference, {implementation: fn})`` for every compared operation."""
    import kornia
    import roma

    g = torch.Generator().manual_seed(seed)
    angles = (torch.rand(3, n, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [[3.1], [1.5], [3.1]]
    )
    roll, pitch, yaw = angles  # (n,) each, float64
    R64 = _elementary(roll, pitch, yaw)  # (n, 3, 3)
    r32, p32, y32 = (a.float() for a in angles)
    R32 = R64.float()
    yield (
        "Euler -> matrix",
        f"{n} rotations",
        R64,
        {
            "rlwg": lambda: euler_to_matrix(r32, p32, y32),
            "roma": lambda: roma.euler_to_rotmat("YXZ", (y32, p32, r32)),
        },
    )
    yield (
        "matrix -> Euler",
        f"{n} rotations",
        torch.stack([roll, pitch, yaw], -1),
        {
            "rlwg": lambda: torch.stack(matrix_to_euler(R32), -1),
            "roma": lambda: torch.stack(roma.rotmat_to_euler("YXZ", R32).unbind(-1)[::-1], -1),
        },
    )
    B = max(n // 16, 1)
    src64 = torch.cumsum(torch.randn(B, 13, 3, generator=g, dtype=torch.float64), dim=1)  # (B, 13, 3)
    s64 = torch.rand(B, generator=g, dtype=torch.float64) * 2 + 0.5  # (B,)
    Rt64, t64 = R64[:B], torch.randn(B, 3, generator=g, dtype=torch.float64)
    dst64 = s64[:, None, None] * src64 @ Rt64.transpose(-1, -2) + t64[:, None]  # (B, 13, 3)
    src, dst = src64.float(), dst64.float()

    def roma_umeyama():
        R, t, s = roma.rigid_points_registration(src, dst, compute_scaling=True)
        return torch.cat([s[:, None], R.flatten(1), t], -1)

    def rlwg_umeyama():
        s, R, t = umeyama(src, dst)
        return torch.cat([s[:, None], R.flatten(1), t], -1)

    yield (
        "Umeyama similarity",
        f"{B} x 13 points",
        torch.cat([s64[:, None], Rt64.flatten(1), t64], -1),
        {"rlwg": rlwg_umeyama, "roma": roma_umeyama},
    )
    Ra, Rb = R64, R64.flip(0)
    ta, tb = (torch.randn(n, 3, generator=g, dtype=torch.float64) for _ in range(2))

    def homog(R, t):
        T = torch.eye(4, dtype=torch.float64).repeat(R.shape[0], 1, 1)
        T[:, :3, :3], T[:, :3, 3] = R, t
        return T

    ref = torch.linalg.inv(homog(Ra, ta) @ homog(Rb, tb))[:, :3]  # (n, 3, 4)
    Ra32, ta32, Rb32, tb32 = Ra.float(), ta.float(), Rb.float(), tb.float()

    def rlwg_se3():
        R, t = invert(*compose(Ra32, ta32, Rb32, tb32))
        return torch.cat([R, t[..., None]], -1)

    def roma_se3():
        T = roma.Rigid(Ra32, ta32).compose(roma.Rigid(Rb32, tb32)).inverse()
        return torch.cat([T.linear, T.translation[..., None]], -1)

    yield ("SE(3) compose + invert", f"{n} poses", ref, {"rlwg": rlwg_se3, "roma": roma_se3})
    F, H, W = 13, 64, 64
    depth64 = torch.rand(F, H, W, generator=g, dtype=torch.float64) * 20 + 0.5
    K64 = torch.tensor([[45.7, 0.0, 31.5], [0.0, 45.7, 31.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    ref = torch.stack(
        [(u - K64[0, 2]) / K64[0, 0] * depth64, (v - K64[1, 2]) / K64[1, 1] * depth64, depth64], -1
    )
    depth, K = depth64.float(), K64.float()
    yield (
        "back-projection",
        f"{F} x {H} x {W} depth",
        ref,
        {
            "rlwg": lambda: backproject(depth, K),
            "kornia": lambda: kornia.geometry.depth.depth_to_3d_v2(depth, K.expand(F, 3, 3)),
        },
    )


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4096, help="rotations / poses per call (Umeyama: n / 16 fits)")
    p.add_argument("--min-run-time", type=float, default=0.5, help="seconds of timing per implementation")
    p.add_argument(
        "--threads", type=int, default=1,
        help="torch threads (1: on a shared machine, an oversubscribed parallel op times its waits)",
    )  # fmt: skip
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    import kornia
    import roma

    results = []
    for op, size, ref, impls in cases(a.n):
        for name, fn in impls.items():
            out = fn().double()
            if out.shape != ref.shape:
                raise RuntimeError(f"{op} / {name}: shape {tuple(out.shape)}, reference {tuple(ref.shape)}")
            err = (out - ref).abs().max().item()
            results.append(
                {"op": op, "size": size, "impl": name, "max_abs_err": err, "ms": _ms(fn, a.min_run_time)}
            )
    rows = []
    for r in results:
        ours = next(x for x in results if x["op"] == r["op"] and x["impl"] == "rlwg")
        rows.append([r["op"], r["size"], r["impl"], f"{r['max_abs_err']:.2e}", f"{r['ms']:.3f}",
                     f"{ours['ms'] / r['ms']:.2f}" if r["impl"] != "rlwg" else "1"])  # fmt: skip
    header = ["operation", "size", "implementation", "max abs error", "ms (median)", "speed vs rlwg"]
    env = {
        "torch": torch.__version__, "roma": getattr(roma, "__version__", "?"), "kornia": kornia.__version__,
        "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(),
    }  # fmt: skip
    print(f"rlwg.geometry vs roma / kornia, float32 on the CPU: {env}")
    print_table(header, rows, align=["left", "left", "left", "right", "right", "right"])
    out = {"env": env, "results": results}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)
    assert all(math.isfinite(r["max_abs_err"]) for r in results)
    return out


if __name__ == "__main__":
    main()
