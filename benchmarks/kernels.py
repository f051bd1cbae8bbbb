"""Times the rlwg kernels against the naive eager PyTorch reference and the same under torch.compile.

For each op and size: median milliseconds of eager / compiled / extension, the extension's speed-ups,
and achieved GB/s against the minimal bytes (DTRI: two depth reads per pixel; so3: two 3x3 reads and
one angle write per pair; log-prob forward+backward: x and mean read once, the gradient written
once), next to the device-to-device copy bandwidth measured in the same run. Prints a Markdown table
and writes JSON.

    python benchmarks/kernels.py --device cuda --json kernels_cuda.json
    python benchmarks/kernels.py --device cpu --no-compile --json kernels_cpu.json
"""

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import sys
import time

import torch

import rlwg.ops as ops
from rlwg.ops import reference

PAPER = "paper"


@dataclasses.dataclass
class Case:
    op: str
    label: str
    min_bytes: int
    eager: object  # () -> None, one call on the next input set
    compiled: object | None
    extension: object
    tags: tuple = ()


def hardware(device: str) -> dict:
    info = {
        "device": device,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "backends": ops.backend_info(),
    }
    if device == "cuda":
        p = torch.cuda.get_device_properties(0)
        info.update(
            gpu=p.name,
            sm_count=p.multi_processor_count,
            gpu_memory_gib=round(p.total_memory / 2**30, 1),
            l2_mib=round(getattr(p, "L2_cache_size", 0) / 2**20, 1),
            cuda=torch.version.cuda,
        )
    return info


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def median_ms(fn, device: str, reps: int, inner: int) -> float:
    """Median over ``reps`` of the mean time of ``inner`` back-to-back calls (device events on CUDA)."""
    for _ in range(3):
        fn()
    sync(device)
    times = []
    for _ in range(reps):
        if device == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for _ in range(inner):
                fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / inner)
        else:
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            times.append((time.perf_counter() - t0) * 1e3 / inner)
    return statistics.median(times)


def copy_bandwidth_gbs(device: str, reps: int) -> float:
    """Device-to-device (or RAM-to-RAM) copy, counting bytes read plus bytes written."""
    n = (1 << 28) if device == "cuda" else (1 << 25)  # 1 GiB / 128 MiB of float32
    src = torch.rand(n, device=device)
    dst = torch.empty_like(src)
    ms = median_ms(lambda: dst.copy_(src), device, reps, 5 if device == "cuda" else 2)
    return 2 * src.numel() * 4 / ms / 1e6


class Rotating:
    """Cycles through a few input sets so repeated calls don't just hit the cache."""

    def __init__(self, sets):
        self.sets, self.k = sets, 0

    def next(self):
        self.k = (self.k + 1) % len(self.sets)
        return self.sets[self.k]


def dtri_case(device, N, H, W, n_sets, compile_, tag=()):
    g = torch.Generator(device="cpu").manual_seed(0)
    sets = []
    for _ in range(n_sets):
        ds = 1 + 4 * torch.rand(N, H, W, generator=g)
        dt = ds * (1 + 0.01 * torch.randn(N, H, W, generator=g))
        w = 0.02 * torch.randn(N, 3, generator=g)
        S = torch.zeros(N, 3, 3)
        S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
        R = torch.matrix_exp(S - S.transpose(1, 2))
        t = 0.05 * torch.randn(N, 3, generator=g)
        f = 0.8 * W
        K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]]).expand(N, 3, 3).contiguous()
        sets.append(tuple(x.to(device) for x in (ds, dt, R, t, K, K.clone())))
    want = reference.dtri_counts(*sets[0])
    got = ops.dtri_counts(*sets[0])
    assert all(torch.equal(a.cpu(), b.cpu()) for a, b in zip(got, want)), "extension and reference disagree"
    rot = Rotating(sets)
    comp = torch.compile(reference.dtri_counts, dynamic=False) if compile_ else None
    return Case(
        "dtri_counts",
        f"{N}x{H}x{W} fp32 nearest",
        2 * N * H * W * 4,
        lambda: reference.dtri_counts(*rot.next()),
        (lambda: comp(*rot.next())) if comp else None,
        lambda: ops.dtri_counts(*rot.next()),
        tag,
    )


def so3_case(device, P, n_sets, compile_, tag=()):
    g = torch.Generator(device="cpu").manual_seed(1)
    sets = [
        (
            torch.linalg.qr(torch.randn(P, 3, 3, generator=g))[0].to(device),
            torch.linalg.qr(torch.randn(P, 3, 3, generator=g))[0].to(device),
        )
        for _ in range(n_sets)
    ]
    torch.testing.assert_close(
        ops.so3_geodesic(*sets[0]), reference.so3_geodesic(*sets[0]), atol=1e-5, rtol=0
    )
    rot = Rotating(sets)
    comp = torch.compile(reference.so3_geodesic, dynamic=False) if compile_ else None
    return Case(
        "so3_geodesic",
        f"{P} pairs fp32",
        P * (2 * 9 * 4 + 4),
        lambda: reference.so3_geodesic(*rot.next()),
        (lambda: comp(*rot.next())) if comp else None,
        lambda: ops.so3_geodesic(*rot.next()),
        tag,
    )


def logprob_case(device, shape, dtype, n_sets, compile_, tag=()):
    g = torch.Generator(device="cpu").manual_seed(2)
    sets = []
    for _ in range(n_sets):
        x = torch.randn(shape, generator=g).to(device, dtype)
        mean = (x.float() + 0.3 * torch.randn(shape, generator=g).to(device)).to(dtype).requires_grad_()
        sets.append((x, mean))
    rot = Rotating(sets)
    comp = torch.compile(reference.gaussian_logprob, dynamic=False) if compile_ else None

    def step(fn):
        def run():
            x, mean = rot.next()
            (grad,) = torch.autograd.grad(fn(x, mean, 0.3).sum(), mean)  # the GRPO case: d/d mean only
            return grad

        return run

    numel = math.prod(shape)
    elem = torch.finfo(dtype).bits // 8
    x0, m0 = sets[0]
    torch.testing.assert_close(
        ops.gaussian_logprob(x0, m0, 0.3), reference.gaussian_logprob(x0, m0, 0.3), rtol=1e-5, atol=1e-4
    )
    return Case(
        "gaussian_logprob fwd+bwd",
        f"{'x'.join(map(str, shape))} {str(dtype).replace('torch.', '')}",
        3 * numel * elem,
        step(reference.gaussian_logprob),
        step(comp) if comp else None,
        step(ops.gaussian_logprob),
        tag,
    )


def cases(device, compile_):
    big = device == "cuda"
    n_sets = 3 if big else 1
    yield lambda: dtri_case(device, 96 if big else 12, 518, 518, n_sets, compile_, (PAPER,))
    yield lambda: dtri_case(
        device, 12 if big else 96, 256 if big else 128, 256 if big else 128, n_sets, compile_
    )
    yield lambda: logprob_case(
        device, (8, 16, 4, 88, 160), torch.bfloat16, 4 if big else 1, compile_, (PAPER,)
    )
    yield lambda: logprob_case(device, (8, 16, 4, 88, 160), torch.float32, 3 if big else 1, compile_)
    yield lambda: logprob_case(device, (8, 16, 4, 44, 80), torch.bfloat16, 4 if big else 1, compile_)
    yield lambda: so3_case(device, 1 << 20, n_sets, compile_, (PAPER,))
    yield lambda: so3_case(device, 1 << 16, n_sets, compile_)


TARGETS = {
    "cuda": [
        ("dtri_counts", "x_eager", 10.0),
        ("dtri_counts", "x_compile", 2.0),
        ("dtri_counts", "copy_frac", 0.6),
        ("gaussian_logprob fwd+bwd", "x_compile", 1.3),
        ("gaussian_logprob fwd+bwd", "copy_frac", 0.7),
        ("so3_geodesic", "copy_frac", 0.5),
    ],
    "cpu": [("dtri_counts", "x_eager", 3.0)],
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--device", default="cuda" if torch.cuda.is_available() else "cpu", choices=["cpu", "cuda"]
    )
    p.add_argument("--json", default="kernels.json", help="where to write the results")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile column")
    p.add_argument("--budget-s", type=float, default=600.0, help="stop compiling new variants past this time")
    args = p.parse_args(argv)
    dev = args.device
    t_start = time.perf_counter()
    reps, inner = (25, 5) if dev == "cuda" else (3, 1)
    result = {"hardware": hardware(dev), "command": " ".join([sys.executable] + sys.argv), "rows": []}
    result["copy_gbs"] = copy_bandwidth_gbs(dev, reps)
    print(
        f"# {result['hardware'].get('gpu', result['hardware']['cpu'])}: copy {result['copy_gbs']:.0f} GB/s",
        flush=True,
    )
    for make in cases(dev, not args.no_compile):
        over = time.perf_counter() - t_start > args.budget_s
        case = make() if not over else None
        if case is None:
            continue
        row = {
            "op": case.op,
            "size": case.label,
            "paper_size": PAPER in case.tags,
            "min_bytes": case.min_bytes,
        }
        row["eager_ms"] = median_ms(case.eager, dev, max(reps // 3, 3), 1)
        row["compile_ms"] = median_ms(case.compiled, dev, reps, inner) if case.compiled else None
        row["ext_ms"] = median_ms(case.extension, dev, reps, inner)
        row["x_eager"] = row["eager_ms"] / row["ext_ms"]
        row["x_compile"] = row["compile_ms"] / row["ext_ms"] if row["compile_ms"] else None
        row["ext_gbs"] = case.min_bytes / row["ext_ms"] / 1e6
        row["copy_frac"] = row["ext_gbs"] / result["copy_gbs"]
        result["rows"].append(row)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
        print(f"{row['op']:26s} {row['size']:28s} ext {row['ext_ms']:.3f} ms", flush=True)
    result["targets"] = []
    for op, key, want in TARGETS[dev]:
        rows = [r for r in result["rows"] if r["op"] == op and r["paper_size"] and r[key] is not None]
        for r in rows:
            result["targets"].append(
                {
                    "op": op,
                    "size": r["size"],
                    "metric": key,
                    "target": want,
                    "got": r[key],
                    "met": r[key] >= want,
                }
            )
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)
    print(markdown(result))
    return 0


def markdown(result) -> str:
    hw = result["hardware"]
    name = hw.get("gpu", f"{hw['cpu']} ({hw['torch_threads']} threads)")
    fmt = lambda v, spec: "-" if v is None else format(v, spec)
    lines = [
        f"{name}, torch {hw['torch']}; copy bandwidth {result['copy_gbs']:.0f} GB/s (read + write)",
        "",
        "| op | size | eager ms | compile ms | ext ms | x eager | x compile | ext GB/s | of copy |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['op']} | {r['size']}{' (paper)' if r['paper_size'] else ''} | {r['eager_ms']:.3f} | "
            f"{fmt(r['compile_ms'], '.3f')} | {r['ext_ms']:.3f} | {r['x_eager']:.1f} | "
            f"{fmt(r['x_compile'], '.2f')} | {r['ext_gbs']:.0f} | {100 * r['copy_frac']:.0f}% |"
        )
    lines += ["", "| target | size | wanted | got | met |", "|---|---|---:|---:|---|"]
    for t in result.get("targets", []):
        lines.append(
            f"| {t['op']} {t['metric']} | {t['size']} | {t['target']} | {t['got']:.2f} | "
            f"{'yes' if t['met'] else 'NO'} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
