"""Times the rlwg kernels against the naive eager PyTorch reference and the same under torch.compile.

For each op and size: median milliseconds of eager / compiled / extension, the extension's speed-ups,
and achieved GB/s against the minimal bytes (DTRI: two depth reads per pixel; so3: two 3x3 reads and
one angle write per pair; log-prob forward+backward: x and mean read once, the gradient written
once), next to the device-to-device copy bandwidth measured in the same run. On CUDA each variant is timed
twice: ``launch`` (plain calls from Python, launch overhead included: what a caller pays) and
``graph`` (CUDA-graph replays: the GPU work alone); DTRI times each CUDA kernel (``ext`` = flat,
``ext_tiled``, ``ext_tiled_gather``). ``--ncu`` adds an Nsight Compute profile of one call of each
extension variant at the paper size (speed of light, occupancy, warp stall reasons, memory workload)
when ``ncu`` is on the PATH; ``--ncu-only`` makes just the profiles. Prints a Markdown table and
writes JSON.

    python benchmarks/kernels.py --device cuda --ncu --json kernels_cuda.json
    python benchmarks/kernels.py --device cpu --no-compile --json kernels_cpu.json
"""

import argparse
import dataclasses
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time

import torch
import torch.utils.benchmark as benchmark

import rlwg.ops as ops
from rlwg.ops import reference

PAPER = "paper"


@dataclasses.dataclass
class Case:
    op: str
    label: str
    min_bytes: int
    sets: list  # input sets, used in rotation
    variants: dict  # "eager" / "compile" / "ext" (/ "ext_tiled", ...) -> fn(*inputs), or None when skipped
    tags: tuple = ()
    errors: list = dataclasses.field(default_factory=list)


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
    """Median over ``reps`` of the mean time of ``inner`` back-to-back calls, by ``torch.utils.benchmark``
    (which synchronises CUDA around each block of calls), on all of torch's threads."""
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    for _ in range(3):
        fn()
    sync(device)
    return statistics.median(timer.timeit(inner).mean * 1e3 for _ in range(reps))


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


def launched(fn, sets):
    """Plain calls from Python: what a caller pays, launch overhead included."""
    rot = Rotating(sets)
    return lambda: fn(*rot.next())


def graphed(fn, sets):
    """One CUDA graph per input set, replayed in rotation: the GPU work without launch overhead."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for inputs in sets:
            for _ in range(2):
                fn(*inputs)
    torch.cuda.current_stream().wait_stream(side)
    graphs = []
    for inputs in sets:
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            fn(*inputs)
        graphs.append(g)
    rot = Rotating(graphs)
    return lambda: rot.next().replay()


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
    comp = torch.compile(reference.dtri_counts, dynamic=False) if compile_ else None
    variants = {"eager": reference.dtri_counts, "compile": comp, "ext": ops.dtri_counts}
    got = ops.dtri_counts(*sets[0])
    assert all(torch.equal(a.cpu(), b.cpu()) for a, b in zip(got, want)), "extension and reference disagree"
    errors = []
    for kernel in ("tiled", "tiled_gather") if device == "cuda" else ():
        name = f"ext_{kernel}"
        variants[name] = lambda *a, k=kernel: ops.dtri_counts(*a, cuda_kernel=k)
        got = variants[name](*sets[0])
        if not all(torch.equal(a.cpu(), b.cpu()) for a, b in zip(got, want)):  # reported, not timed
            head = lambda pair: [c[:4].tolist() for c in pair]
            errors.append(f"{name} counts {head(got)} != reference {head(want)} (first 4 pairs)")
            variants[name] = None
    label = f"{N}x{H}x{W} fp32 nearest"
    return Case("dtri_counts", label, 2 * N * H * W * 4, sets, variants, tag, errors)


def so3_case(device, P, n_sets, compile_, tag=(), layout="row-major"):
    g = torch.Generator(device="cpu").manual_seed(1)

    # QR's Q comes back column-major; .contiguous() gives the row-major layout poses have in the pipeline.
    # The kernels read either through the strides (no copy): "column-major" times that case.
    def rot3():
        Q = torch.linalg.qr(torch.randn(P, 3, 3, generator=g))[0]  # (P, 3, 3) column-major
        Q = Q.contiguous() if layout == "row-major" else Q.transpose(1, 2).contiguous().transpose(1, 2)
        return Q.to(device)

    sets = [(rot3(), rot3()) for _ in range(n_sets)]
    torch.testing.assert_close(
        ops.so3_geodesic(*sets[0]), reference.so3_geodesic(*sets[0]), atol=1e-5, rtol=0
    )
    comp = torch.compile(reference.so3_geodesic, dynamic=False) if compile_ else None
    variants = {"eager": reference.so3_geodesic, "compile": comp, "ext": ops.so3_geodesic}
    return Case("so3_geodesic", f"{P} pairs fp32 {layout}", P * (2 * 9 * 4 + 4), sets, variants, tag)


def logprob_case(device, shape, dtype, n_sets, compile_, tag=(), wrt="mean"):
    """``wrt="mean"``: the GRPO case, d/d mean only; ``"both"``: d/dx and d/dmean (one fused pass)."""
    g = torch.Generator(device="cpu").manual_seed(2)
    sets = []
    for _ in range(n_sets):
        x = torch.randn(shape, generator=g).to(device, dtype).requires_grad_(wrt == "both")
        mean = (
            (x.detach().float() + 0.3 * torch.randn(shape, generator=g).to(device)).to(dtype).requires_grad_()
        )
        sets.append((x, mean))
    comp = torch.compile(reference.gaussian_logprob, dynamic=False) if compile_ else None

    def step(fn):
        def run(x, mean):
            return torch.autograd.grad(fn(x, mean, 0.3).sum(), (x, mean) if wrt == "both" else (mean,))

        return run

    numel = math.prod(shape)
    elem = torch.finfo(dtype).bits // 8
    x0, m0 = sets[0][0].detach(), sets[0][1]
    torch.testing.assert_close(
        ops.gaussian_logprob(x0, m0, 0.3), reference.gaussian_logprob(x0, m0, 0.3), rtol=1e-5, atol=1e-4
    )
    variants = {"eager": step(reference.gaussian_logprob), "compile": step(comp) if comp else None}
    variants["ext"] = step(ops.gaussian_logprob)
    label = f"{'x'.join(map(str, shape))} {str(dtype).replace('torch.', '')}"
    if wrt == "both":  # x and mean read once, both gradients written once
        return Case("gaussian_logprob fwd+bwd x,mean", label, 4 * numel * elem, sets, variants, tag)
    return Case("gaussian_logprob fwd+bwd", label, 3 * numel * elem, sets, variants, tag)


def cases(device, compile_):
    """``(op, make)`` pairs, paper sizes first, so a time budget that runs out skips the smaller sizes."""
    big = device == "cuda"
    n_sets = 3 if big else 1
    lp_sets = 4 if big else 1
    paper_lp = (8, 16, 4, 88, 160)
    dtri, lp, so3 = "dtri_counts", "gaussian_logprob", "so3_geodesic"
    yield dtri, lambda: dtri_case(device, 96 if big else 12, 518, 518, n_sets, compile_, (PAPER,))
    yield lp, lambda: logprob_case(device, paper_lp, torch.bfloat16, lp_sets, compile_, (PAPER,))
    yield so3, lambda: so3_case(device, 1 << 20, n_sets, compile_, (PAPER,))
    yield so3, lambda: so3_case(device, 1 << 20, n_sets, compile_, (PAPER,), layout="column-major")
    yield lp, lambda: logprob_case(device, paper_lp, torch.bfloat16, lp_sets, compile_, (PAPER,), wrt="both")
    yield (
        dtri,
        lambda: dtri_case(
            device, 12 if big else 96, 256 if big else 128, 256 if big else 128, n_sets, compile_
        ),
    )
    yield lp, lambda: logprob_case(device, paper_lp, torch.float32, 3 if big else 1, compile_)
    yield lp, lambda: logprob_case(device, (8, 16, 4, 44, 80), torch.bfloat16, lp_sets, compile_)
    yield so3, lambda: so3_case(device, 1 << 16, n_sets, compile_)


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
    p.add_argument("--ncu", action="store_true", help="add Nsight Compute profiles (when ncu is on the PATH)")
    p.add_argument("--ncu-only", action="store_true", help="only the Nsight Compute profiles, no timings")
    p.add_argument(
        "--ops", nargs="+", choices=PROFILE_OPS, default=list(PROFILE_OPS), help="time only these ops"
    )
    p.add_argument("--profile-op", choices=PROFILE_OPS, help=argparse.SUPPRESS)  # the process ncu profiles
    args = p.parse_args(argv)
    if args.profile_op:
        profile_once(args.profile_op)
        return 0
    dev = args.device
    if args.ncu_only:
        prof = {"hardware": hardware(dev), "ncu": ncu_profiles(dev, os.path.splitext(args.json)[0])}
        with open(args.json, "w") as f:
            json.dump(prof, f, indent=1)
        print("\n".join(ncu_markdown(prof["ncu"])))
        return 0
    t_start = time.perf_counter()
    reps, inner = (25, 5) if dev == "cuda" else (3, 1)
    result = {"hardware": hardware(dev), "command": " ".join([sys.executable] + sys.argv), "rows": []}
    result["copy_gbs"] = copy_bandwidth_gbs(dev, reps)
    print(
        f"# {result['hardware'].get('gpu', result['hardware']['cpu'])}: copy {result['copy_gbs']:.0f} GB/s",
        flush=True,
    )
    modes = ["launch", "graph"] if dev == "cuda" else ["launch"]
    for op, make in cases(dev, not args.no_compile):
        if op not in args.ops:
            continue
        if time.perf_counter() - t_start > args.budget_s:
            print("# time budget spent: remaining sizes skipped", flush=True)
            break
        case = make()
        row = {
            "op": case.op,
            "size": case.label,
            "paper_size": PAPER in case.tags,
            "min_bytes": case.min_bytes,
            "ext_variants": ext_variants(case),
        }
        if case.errors:
            row["errors"] = list(case.errors)
        for mode in modes:
            ms = {}
            for name, fn in case.variants.items():
                if fn is None:
                    ms[name] = None
                    continue
                try:
                    call = launched(fn, case.sets) if mode == "launch" else graphed(fn, case.sets)
                    slow = name == "eager" and mode == "launch"
                    ms[name] = median_ms(call, dev, max(reps // 3, 3) if slow else reps, 1 if slow else inner)
                except Exception as err:  # a variant that can't be captured in a graph is reported, not fatal
                    ms[name] = None
                    row.setdefault("errors", []).append(f"{mode}/{name}: {type(err).__name__}: {err}"[:300])
            r = {f"{k}_ms": v for k, v in ms.items()}
            for name in ext_variants(case):
                # "ext" keeps the plain keys (x_eager, ...); other kernels prefix theirs (ext_tiled_x_eager)
                pre = "" if name == "ext" else f"{name}_"
                t = ms[name]
                r[f"{pre}x_eager"] = ms["eager"] / t if ms["eager"] and t else None
                r[f"{pre}x_compile"] = ms["compile"] / t if ms["compile"] and t else None
                r[f"{name}_gbs"] = case.min_bytes / t / 1e6 if t else None
                r[f"{pre}copy_frac"] = r[f"{name}_gbs"] / result["copy_gbs"] if r[f"{name}_gbs"] else None
            row[mode] = r
        result["rows"].append(row)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
        print(
            f"{row['op']:26s} {row['size']:28s} "
            + " ".join(f"{m}: {v} {row[m][f'{v}_ms']} ms" for m in modes for v in row["ext_variants"])
        )
    result["targets"] = []
    for op, key, want in TARGETS[dev]:
        for r in result["rows"]:
            for mode in modes:
                for name in r["ext_variants"]:
                    got = r[mode].get(key if name == "ext" else f"{name}_{key}")
                    if r["op"] == op and r["paper_size"] and got is not None:
                        result["targets"].append(
                            dict(op=op, size=r["size"], mode=mode, kernel=name, metric=key, target=want,
                                 got=got, met=got >= want)
                        )  # fmt: skip
    if args.ncu:
        result["ncu"] = ncu_profiles(dev, os.path.splitext(args.json)[0] + "_ncu")
    with open(args.json, "w") as f:
        json.dump(result, f, indent=1)
    print(markdown(result))
    return 0


def ext_variants(case) -> list:
    return [name for name in case.variants if name.startswith("ext")]


# Nsight Compute: what bounds each kernel. Sections of the "details" page, plus the warp stall reasons
# (average warps stalled per issued instruction, by reason).
NCU_SECTIONS = ("SpeedOfLight", "Occupancy", "LaunchStats", "WarpStateStats", "MemoryWorkloadAnalysis")
NCU_STALLS = r"regex:smsp__average_warps_issue_stalled_.*_per_issue_active\.ratio"
PROFILE_OPS = ("dtri_counts", "gaussian_logprob", "so3_geodesic")


def profile_cases(op: str):
    """The paper-size case of ``op`` for one profiled call of each extension variant (no compile)."""
    if op == "dtri_counts":
        return [dtri_case("cuda", 96, 518, 518, 1, False, (PAPER,))]
    if op == "gaussian_logprob":
        return [logprob_case("cuda", (8, 16, 4, 88, 160), torch.bfloat16, 1, False, (PAPER,), wrt=w)
                for w in ("mean", "both")]  # fmt: skip
    return [
        so3_case("cuda", 1 << 20, 1, False, (PAPER,), layout=lay) for lay in ("row-major", "column-major")
    ]


def profile_once(op: str) -> None:
    """Run under ``ncu --profile-from-start off``: warm each variant up, then profile one call of each."""
    for case in profile_cases(op):
        for name in ext_variants(case):
            fn = case.variants[name]
            for _ in range(3):
                fn(*case.sets[0])
            torch.cuda.synchronize()
            torch.cuda.profiler.start()
            fn(*case.sets[0])
            torch.cuda.synchronize()
            torch.cuda.profiler.stop()


def parse_ncu_csv(text: str) -> list:
    """``ncu --csv --page details`` -> one dict per profiled kernel launch: name, grid, block, metrics."""
    import csv

    lines = [ln for ln in text.splitlines() if ln.startswith('"')]
    kernels: dict = {}
    for rec in csv.DictReader(lines):
        k = kernels.setdefault(
            rec["ID"],
            {"kernel": rec["Kernel Name"][:160], "grid": rec.get("Grid Size"), "block": rec.get("Block Size"),
             "metrics": {}},
        )  # fmt: skip
        unit = rec.get("Metric Unit") or ""
        k["metrics"][f"{rec['Section Name']}: {rec['Metric Name']}" + (f" [{unit}]" if unit else "")] = rec[
            "Metric Value"
        ]
    return list(kernels.values())


def ncu_profiles(dev: str, stem: str, timeout_s: float = 120.0) -> dict:
    """One ``ncu`` process per op (``--clock-control none``: the card's clocks as found); the raw CSV
    goes to ``<stem>_<op>.csv``. Skipped, with the reason recorded, when ``ncu`` is not on the PATH."""
    exe = shutil.which("ncu")
    if dev != "cuda" or exe is None:
        return {"skipped": "ncu not on the PATH" if exe is None else "ncu profiles need --device cuda"}
    out = {"ncu": exe}
    for op in PROFILE_OPS:
        base = [exe, "--clock-control", "none", "--profile-from-start", "off", "--csv", "--page", "details"]
        base += [a for sec in NCU_SECTIONS for a in ("--section", sec)]
        script = [sys.executable, os.path.abspath(__file__), "--device", "cuda", "--profile-op", op]
        t0 = time.perf_counter()
        # retry without the stall metrics if this ncu lacks them
        for extra in (["--metrics", NCU_STALLS], []):
            try:
                proc = subprocess.run(
                    base + extra + script, capture_output=True, text=True, timeout=timeout_s
                )
            except subprocess.TimeoutExpired:
                out[op] = {"error": f"ncu timed out after {timeout_s:.0f} s"}
                break
            if proc.returncode == 0:
                break
        else:
            out[op] = {"error": f"ncu exit {proc.returncode}: {(proc.stderr or proc.stdout)[-600:]}"}
        if op in out:
            continue
        with open(f"{stem}_{op}.csv", "w") as f:
            f.write(proc.stdout)
        out[op] = {"seconds": round(time.perf_counter() - t0, 1), "kernels": parse_ncu_csv(proc.stdout)}
        print(f"# ncu {op}: {len(out[op]['kernels'])} kernels profiled", flush=True)
    return out


NCU_SUMMARY = (
    ("Duration", "GPU Speed Of Light Throughput: Duration"),
    ("memory %", "GPU Speed Of Light Throughput: Memory Throughput"),
    ("DRAM %", "GPU Speed Of Light Throughput: DRAM Throughput"),
    ("SM %", "GPU Speed Of Light Throughput: Compute (SM) Throughput"),
    ("occupancy %", "Occupancy: Achieved Occupancy"),
    ("regs", "Launch Statistics: Registers Per Thread"),
)


def number(text: str):
    """An ncu metric value ("1,234.5") as a float, None when it is not a number."""
    try:
        return float(text.replace(",", ""))
    except ValueError:
        return None


def ncu_cell(metrics: dict, key: str) -> str:
    """The value of the first metric named ``key...``, with its unit unless that is %."""
    for name, value in metrics.items():
        if name.startswith(key):
            unit = name[name.rindex("[") + 1 : -1] if name.endswith("]") else "%"
            return value if unit == "%" else f"{value} {unit}"
    return "-"


def ncu_markdown(prof: dict) -> list:
    if not prof or "skipped" in prof:
        return [f"ncu: {prof.get('skipped', 'not run')}" if prof else "ncu: not run (--ncu)"]
    lines = ["| op | kernel | " + " | ".join(h for h, _ in NCU_SUMMARY) + " | top stalls |",
             "|---|---|" + "---:|" * len(NCU_SUMMARY) + "---|"]  # fmt: skip
    for op in PROFILE_OPS:
        if "error" in prof.get(op, {}):
            lines.append(f"| {op} | {prof[op]['error'][:200]} |")
            continue
        for k in prof.get(op, {}).get("kernels", []):
            m = k["metrics"]
            stalls = sorted(
                ((number(v), name.split("stalled_")[1].split("_per_issue")[0]) for name, v in m.items()
                 if "issue_stalled_" in name and number(v) is not None), reverse=True,
            )[:3]  # fmt: skip
            lines.append(
                f"| {op} | {k['kernel'][:60]} | "
                + " | ".join(ncu_cell(m, key) for _, key in NCU_SUMMARY)
                + " | "
                + ", ".join(f"{n} {v:.1f}" for v, n in stalls)
                + " |"
            )
    return lines


def markdown(result) -> str:
    hw = result["hardware"]
    name = hw.get("gpu", f"{hw['cpu']} ({hw['torch_threads']} threads)")
    fmt = lambda v, spec: "-" if v is None else format(v, spec)
    lines = [
        f"{name}, torch {hw['torch']}; copy bandwidth {result['copy_gbs']:.0f} GB/s (read + write)",
        "",
        "| op | size | timing | kernel | eager ms | compile ms | ext ms | x eager | x compile | ext GB/s "
        "| of copy |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        for mode in ("launch", "graph"):
            if mode not in r:
                continue
            m = r[mode]
            for v in r["ext_variants"]:
                pre = "" if v == "ext" else f"{v}_"
                frac = m[f"{pre}copy_frac"]
                lines.append(
                    f"| {r['op']} | {r['size']}{' (paper)' if r['paper_size'] else ''} | {mode} | {v} | "
                    f"{fmt(m['eager_ms'], '.3f')} | {fmt(m['compile_ms'], '.3f')} | "
                    f"{fmt(m[f'{v}_ms'], '.3f')} | "
                    f"{fmt(m[f'{pre}x_eager'], '.1f')} | {fmt(m[f'{pre}x_compile'], '.2f')} | "
                    f"{fmt(m[f'{v}_gbs'], '.0f')} | {fmt(frac and 100 * frac, '.0f')}% |"
                )
    lines += [
        "",
        "| target | size | timing | kernel | wanted | got | met |",
        "|---|---|---|---|---:|---:|---|",
    ]
    for t in result.get("targets", []):
        lines.append(
            f"| {t['op']} {t['metric']} | {t['size']} | {t['mode']} | {t.get('kernel', 'ext')} | "
            f"{t['target']} | {t['got']:.2f} | {'yes' if t['met'] else 'NO'} |"
        )
    if "ncu" in result:
        lines += [""] + ncu_markdown(result["ncu"])
    errors = [e for r in result["rows"] for e in r.get("errors", [])]
    return "\n".join(lines + ([""] + [f"- {e}" for e in errors] if errors else []))


if __name__ == "__main__":
    raise SystemExit(main())
