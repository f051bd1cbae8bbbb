"""Speed and accuracy of the frozen 3D evaluator (the shipped TinyGeometryNet) under its inference options.

The evaluator is the largest phase of a GRPO iteration on the GPU (benchmarks/RESULTS.md). This times
the library's own ``TinyGeometryNet.__call__`` on one iteration's worth of videos, once per variant of
``rlwg.evaluators.tiny_geometry.InferenceOptions`` (precision, channels-last, compiled network,
compiled refinement, all pairs refined at once), all in one process on the same videos:

- the median wall time of a call over ``--repeats`` (after ``--warmup`` calls), videos/s, peak memory;
- the split of one call into its phases (``tiny_geometry.net`` / ``.refine`` / ``.consistency``, the
  profiler ranges the library marks), device time where the device is CUDA;
- the network's counted FLOPs and its MFU against the matmul rate measured in the same run;
- accuracy against the ``fp32`` variant on the same videos: T, R and DTRI (the rewards' own scoring,
  ``rlwg.rewards.metric_scores``) and the readable flags, per source.

Two sources of videos, ``--videos`` each: true renders of the synthetic world (seen / val), and SDE
rollouts of the shipped SFT model from the same contexts (10 steps, eta 1: what GRPO's rewards read).
Examples::

    python benchmarks/evaluator_speed.py --device cpu --videos 4 --repeats 2 --variants fp32,fp32_cl
    python benchmarks/evaluator_speed.py --device cuda --videos 128 \
        --out benchmarks/results/evaluator_speed_h100.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # benchmarks/kernels.py would shadow the PyPI package `kernels`
sys.path.insert(0, str(ROOT))

from benchmarks.grpo_throughput import hardware_name, matmul_rate  # noqa: E402
from rlwg.evaluators.tiny_geometry import InferenceOptions, load_pretrained  # noqa: E402

VARIANTS = {
    "fp32": InferenceOptions(precision="fp32"),
    "fp32_cl": InferenceOptions(precision="fp32", channels_last=True),
    "bf16": InferenceOptions(precision="bf16"),
    "bf16_cl": InferenceOptions(precision="bf16", channels_last=True),
    "bf16_cl_cnet": InferenceOptions(precision="bf16", channels_last=True, compile_net=True),
    "bf16_cl_cnet_cref": InferenceOptions(
        precision="bf16", channels_last=True, compile_net=True, compile_refine=True
    ),
    "fp32_cref": InferenceOptions(precision="fp32", compile_refine=True),
    "fp32_par": InferenceOptions(precision="fp32", parallel_pairs=True),
    "fp32_cref_par": InferenceOptions(precision="fp32", compile_refine=True, parallel_pairs=True),
    "fp32_graph": InferenceOptions(precision="fp32", cuda_graph=True),
    "fp32_cref_graph": InferenceOptions(precision="fp32", compile_refine=True, cuda_graph=True),
    "fp32_par_graph": InferenceOptions(precision="fp32", parallel_pairs=True, cuda_graph=True),
    "fp32_cref_par_graph": InferenceOptions(
        precision="fp32", compile_refine=True, parallel_pairs=True, cuda_graph=True
    ),
    "fp32_cl_cnet_cref_graph": InferenceOptions(
        precision="fp32", channels_last=True, compile_net=True, compile_refine=True, cuda_graph=True
    ),
}
PHASES = ("tiny_geometry.net", "tiny_geometry.refine", "tiny_geometry.consistency")


def make_videos(n: int, device: torch.device, seed: int = 0) -> dict[str, tuple[torch.Tensor, dict]]:
    """``{source: (video (n, 13, 3, 64, 64), context)}`` for the true renders and the SFT model's rollouts."""
    from rlwg.data.synthetic.dataset import SyntheticSequenceDataset
    from rlwg.diffusion.rollout import rollout
    from rlwg.models import PixelAutoencoder, load_world_model

    ds = SyntheticSequenceDataset("seen", "val", n, device=str(device))
    samples = [ds[i] for i in range(n)]
    context = {k: torch.stack([s[k] for s in samples]).to(device) for k in ("actions", "R", "t", "K")}
    renders = torch.stack([s["frames"] for s in samples]).to(device)  # (n, T, 3, H, W)
    model = load_world_model("sft_default", device=device)
    with torch.no_grad():
        traj = rollout(
            model, PixelAutoencoder(), renders[:, 0], context["actions"], 1, num_steps=10, eta=1.0, seed=seed
        )
    return {"render": (renders, context), "rollout": (traj.video.float().clamp(0, 1), context)}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_calls(net, video: torch.Tensor, warmup: int, repeats: int) -> dict:
    device = video.device
    for _ in range(warmup):
        net(video)
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        net(video)
        _sync(device)
        times.append(time.perf_counter() - t0)
    out = {"seconds": statistics.median(times), "seconds_all": times}
    if device.type == "cuda":
        out["peak_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def phase_split(net, video: torch.Tensor) -> dict:
    """Seconds of each profiler range of one call (device time on CUDA, CPU time elsewhere)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if video.is_cuda else [])
    with profile(activities=activities) as prof:
        net(video)
        _sync(video.device)
    out = {}
    for ev in prof.key_averages():
        if ev.key in PHASES:
            cpu = ev.cpu_time_total / 1e6
            dev = getattr(ev, "device_time_total", getattr(ev, "cuda_time_total", 0.0)) / 1e6
            out[ev.key.split(".")[1]] = {"cpu_s": cpu, "device_s": dev}
    events = prof.key_averages()
    top = sorted(events, key=lambda e: -e.self_cpu_time_total)[:12]
    out["top_self_cpu"] = [
        {"op": e.key, "calls": e.count, "self_cpu_s": e.self_cpu_time_total / 1e6} for e in top
    ]
    if video.is_cuda:
        attr = (
            "self_device_time_total" if hasattr(top[0], "self_device_time_total") else "self_cuda_time_total"
        )
        topd = sorted(events, key=lambda e: -getattr(e, attr))[:12]
        out["top_self_device"] = [
            {"op": e.key, "calls": e.count, "self_device_s": getattr(e, attr) / 1e6} for e in topd
        ]
    return out


def net_flops(net, video: torch.Tensor) -> int:
    """FLOPs of the network's forward on ``video`` (torch's counter; the refinement is not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        net.forward(video)
    return counter.get_total_flops()


def accuracy(est, ref, video, context) -> dict:
    """T, R, DTRI of ``est`` against those of ``ref`` (the fp32 reading) of the same videos."""
    from rlwg.rewards.registry import Evaluation
    from rlwg.rewards.scores import metric_scores

    class _V:
        pass

    v = _V()
    v.video = video
    a = metric_scores(v, context, Evaluation(geometry=est))
    b = metric_scores(v, context, Evaluation(geometry=ref))
    out = {"valid_agree": float((est.valid == ref.valid).float().mean())}
    for k in ("T", "R", "DTRI"):
        both = a[k].isfinite() & b[k].isfinite()
        d = (a[k] - b[k])[both].abs().double()
        scale = b[k][both].abs().double().mean().clamp_min(1e-12)
        out[k] = {
            "max_abs": float(d.max()) if d.numel() else 0.0,
            "mean_abs": float(d.mean()) if d.numel() else 0.0,
            "mean_ref": float(b[k][both].double().mean()) if d.numel() else float("nan"),
            "rel_mean_abs": float(d.mean() / scale) if d.numel() else 0.0,
        }
    return out


def run(args, on_variant=None) -> dict:
    """Every variant of ``args.variants`` on the same videos; ``on_variant(summary)`` after each one."""
    device = torch.device(args.device)
    torch.manual_seed(0)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}")
    if "fp32" not in names:
        names = ["fp32", *names]  # the accuracy reference
    sources = make_videos(args.videos, device)
    rate = matmul_rate(device)
    net = load_pretrained(device=device)
    results = {}
    refs = {}
    for name in names:
        row = {"options": VARIANTS[name].__dict__.copy()}
        try:
            net.configure_inference(VARIANTS[name])
            for src, (video, context) in sources.items():
                r = time_calls(net, video, args.warmup, args.repeats)
                with torch.no_grad():
                    est = net(video)
                if name == "fp32":
                    refs[src] = est
                r["videos_per_s"] = video.shape[0] / r["seconds"]
                r["accuracy_vs_fp32"] = accuracy(est, refs[src], video, context)
                row[src] = r
            video = sources["rollout"][0]
            row["phases"] = phase_split(net, video)
            net_s = row["phases"].get("net", {}).get("device_s" if device.type == "cuda" else "cpu_s", 0.0)
            flops = net_flops(net, video)
            row["net_flops"] = flops
            row["net_mfu"] = flops / net_s / rate["flops_per_s"] if net_s > 0 else None
        except Exception as err:  # a variant that cannot run here (e.g. no compiler) is reported, not fatal
            row["error"] = f"{type(err).__name__}: {err}"[:500]
        results[name] = row
        if on_variant is not None:
            on_variant(summary(args, sources, rate, results))
        seconds = row.get("rollout", {}).get("seconds", row.get("error"))
        print(f"[evaluator_speed] {name}: {seconds}", flush=True)
    net.configure_inference(InferenceOptions())
    return summary(args, sources, rate, results)


def summary(args, sources: dict, rate: dict, results: dict) -> dict:
    return {
        "hardware": hardware_name(args.device),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "videos_per_source": args.videos,
        "frames": int(sources["render"][0].shape[1]),
        "matmul_rate": rate,
        "variants": results,
    }


def table(out: dict) -> str:
    lines = [
        f"TinyGeometryNet.__call__ on {out['videos_per_source']} videos x {out['frames']} frames, "
        f"{out['hardware']}",
        "| variant | rollouts s/call | videos/s | net s | refine s | consistency s | net MFU | T rel diff "
        "| R rel diff | DTRI max diff | readable agree |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    key = "device_s" if "cuda" in out["hardware"].lower() or "nvidia" in out["hardware"].lower() else "cpu_s"
    nan = float("nan")
    for name, row in out["variants"].items():
        if "error" in row:
            lines.append(f"| {name} | error: {row['error'][:80]} |" + " |" * 9)
            continue
        r, ph, acc = row["rollout"], row["phases"], row["rollout"]["accuracy_vs_fp32"]
        mfu = f"{100 * row['net_mfu']:.1f} %" if row.get("net_mfu") else "-"
        lines.append(
            f"| {name} | {r['seconds']:.4f} | {r['videos_per_s']:.1f} | "
            + " | ".join(f"{ph.get(p, {}).get(key, nan):.4f}" for p in ("net", "refine", "consistency"))
            + f" | {mfu} | {acc['T']['rel_mean_abs']:.2e} | {acc['R']['rel_mean_abs']:.2e} | "
            f"{acc['DTRI']['max_abs']:.2e} | {acc['valid_agree']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--videos", type=int, default=128, help="videos per source (an iteration's rollouts)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {sorted(VARIANTS)}")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=None, help="write the JSON here")
    args = p.parse_args(argv)
    if args.videos < 1 or args.repeats < 1 or args.warmup < 0:
        p.error("--videos and --repeats must be >= 1 and --warmup >= 0")

    def write(
        out: dict,
    ) -> None:  # after every variant: a run stopped by its time limit keeps what it measured
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(out, indent=2) + "\n")

    out = run(args, on_variant=write)
    print(table(out))
    return out


if __name__ == "__main__":
    main()
