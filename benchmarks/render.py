"""Times the synthetic renderer: one 13-frame clip at 64 x 64 and 128 x 128 on one CPU core.

Variants, timed in the same run on the same clips:
- ``batched``: the renderer as the dataset calls it, all 13 frames in one ``render`` call;
- ``per_frame``: the unbatched baseline, 13 calls of one frame each;
- on CUDA (when present, or ``--device cuda``): ``batched`` again, plus a training batch of clips.
Each clip is a real sample scene (seen and unseen families); the figure is the median over clips
and repeats. Prints a Markdown table with the hardware and writes JSON.

    python benchmarks/render.py --json benchmarks/results/render.json
"""

import argparse
import json
import os
import platform
import statistics
import time

import torch

from rlwg.data.synthetic import build_sequence, default_intrinsics, render

TARGET_MS = {64: 50.0, 128: 200.0}


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _time(fn, args: tuple, device: str, repeats: int) -> list[tuple[float, float]]:
    """``(wall, process CPU)`` milliseconds of ``fn(*args)``, ``repeats`` times (CUDA synchronised around
    each call). On a shared machine the process CPU time is the steadier figure of the two; it is why this
    loop is not ``torch.utils.benchmark``'s, which measures wall time only."""
    out = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        fn(*args)
        if device == "cuda":
            torch.cuda.synchronize()
        out.append(((time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
    return out


def _batched(clip, K, size):
    return render(clip.scene, clip.R, clip.t, K, size, size)


def _per_frame(clip, K, size):
    return [render(clip.scene, clip.R[k], clip.t[k], K, size, size) for k in range(len(clip.R))]


def bench_size(size: int, clips: list, repeats: int, use_cuda: bool, cuda_batch: int) -> list[dict]:
    rows = []
    K = default_intrinsics(size, size)
    for name, fn in (("batched", _batched), ("per_frame", _per_frame)):
        for c in clips[:2]:
            fn(c, K, size)  # warm-up
        ms = [m for c in clips for m in _time(fn, (c, K, size), "cpu", repeats)]
        rows.append({"device": "cpu (1 thread)", "variant": name, "size": size, "clips": 1, "ms": ms})
    if use_cuda:
        Kc = K.cuda()
        gpu = [c.__class__(c.scene.to("cuda"), c.R.cuda(), c.t.cuda(), c.actions, c.seed) for c in clips]
        for c in gpu[:2]:
            _batched(c, Kc, size)
        ms = [m for c in gpu for m in _time(_batched, (c, Kc, size), "cuda", repeats)]
        rows.append({"device": "cuda", "variant": "batched", "size": size, "clips": 1, "ms": ms})
        batch = [gpu[i % len(gpu)] for i in range(cuda_batch)]
        ms = _time(_render_all, (batch, Kc, size), "cuda", repeats)
        rows.append({"device": "cuda", "variant": "batched", "size": size, "clips": cuda_batch, "ms": ms})
    return rows


def _render_all(batch, K, size):
    return [_batched(c, K, size) for c in batch]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    p.add_argument("--clips", type=int, default=8, help="clips (half seen, half unseen scenes)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--cuda-batch", type=int, default=32, help="clips per CUDA batch timing")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    use_cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())

    clips = [build_sequence("seen", "eval", i) for i in range(args.clips // 2)]
    clips += [build_sequence("unseen", "eval", i) for i in range(args.clips - args.clips // 2)]
    rows = [
        r for size in args.sizes for r in bench_size(size, clips, args.repeats, use_cuda, args.cuda_batch)
    ]

    hardware = {
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name() if use_cuda else None,
        "python": platform.python_version(),
    }
    print(f"hardware: {hardware}")
    print(f"load average: {os.getloadavg()}")
    print("| device | variant | size | clips | median ms | p90 ms | median CPU ms | ms / clip | target |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        wall, cpu = [m[0] for m in r["ms"]], [m[1] for m in r["ms"]]
        r["median_ms"], r["median_cpu_ms"] = statistics.median(wall), statistics.median(cpu)
        r["p90_ms"] = statistics.quantiles(wall, n=10)[-1] if len(wall) > 1 else r["median_ms"]
        cpu_target = r["device"].startswith("cpu") and r["size"] in TARGET_MS
        target = f"< {TARGET_MS[r['size']]:.0f} ms" if cpu_target else ""
        size = f"{r['size']}x{r['size']}"
        print(
            f"| {r['device']} | {r['variant']} | {size} | {r['clips']} | {r['median_ms']:.1f} "
            f"| {r['p90_ms']:.1f} | {r['median_cpu_ms']:.1f} | {r['median_ms'] / r['clips']:.2f} | {target} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"hardware": hardware, "load_average": os.getloadavg(), "frames": 13, "rows": rows},
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
