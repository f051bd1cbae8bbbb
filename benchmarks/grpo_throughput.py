"""Rollouts per second of the library's GRPO loop on the embedded default, today's path beside the fast one.

One GRPO iteration is ``GRPOModule.training_step`` run by a Lightning Trainer built by ``rlwg.fit``'s own
CLI from a shipped config (no copy of the step): sample (the SDE rollouts), evaluate (the frozen
evaluators), rewards, update (the per-step loss, backward and AdamW), and data (the time the step waited
for its batch). Three sizes:

- ``grounding``: ``configs/grounding.yaml`` at the grounding experiment's size, 16 contexts x G 8 = 128
  rollouts, 10 SDE steps, 60 % of them (6) trained;
- ``grounding512``: the same with 64 contexts, 512 rollouts per update;
- ``demo``: ``configs/grpo.yaml`` as the README's main command runs it (4 contexts x G 4, 10 steps, 3
  trained).

Paths (``--paths``, run one after the other in one process, so on one machine and state):

- ``today``: the loop as it ran before the fast path existed: one sampler call per context
  (``sample_batch_size=1``), one group per update forward (``micro_batch_size=G``), every frame of each
  context rendered;
- ``fast``: every context in one sampler call and one update forward per trained step (the defaults),
  only frame 0 of each context rendered (``context_only``), and on CUDA ``compile_blocks``.
- ``fast_eval``: ``fast`` with the 3D evaluator's inference options ``FAST_EVAL_OPTIONS`` (channels-last,
  compiled network and Gauss-Newton stage: ``configs/grounding.yaml``'s ``evaluator_inference``, which
  ``today`` and ``fast`` set to null; ``benchmarks/evaluator_speed.py`` times each option alone).
- ``fast_graph``: ``fast_eval`` with the geometry after the evaluator's network replayed from a CUDA graph
  (``InferenceOptions.cuda_graph``).

Printed: a table per path (rollouts/s, seconds per phase, peak memory, FLOPs, MFU per phase against
the FLOP floor from counted FLOPs and the matmul rate measured in the same run) and the ratio fast/today;
``--out`` writes the JSON (the hardware named in it). Examples::

    python benchmarks/grpo_throughput.py --size demo --iters 2 --warmup 1 --out /tmp/tp_demo.json
    python benchmarks/grpo_throughput.py --size grounding --device cuda --iters 5 --warmup 2 \\
        --out benchmarks/results/grpo_throughput_cuda.json
    python benchmarks/grpo_throughput.py --size grounding --device cuda --paths fast --side-by-side 3

``--side-by-side P`` also starts ``P`` copies of the fast path at once (three reward sets sharing one
card) and reports each one's rollouts/s against the path alone.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from lightning.pytorch.callbacks import Callback

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # benchmarks/kernels.py would shadow the PyPI package `kernels` that transformers imports

SIZES = {
    "grounding": {
        "config": "configs/grounding.yaml",
        "args": [
            "--data.init_args.batch_size=16",
            "--model.init_args.sampler.num_steps=10",
            "--model.init_args.group_size=8",
            "--model.init_args.update.timestep_fraction=0.6",
        ],
    },
    "demo": {"config": "configs/grpo.yaml", "args": []},
}
# the size a null-control-flat update needs: 64 contexts x G 8 = 512 rollouts per update
SIZES["grounding512"] = {
    "config": SIZES["grounding"]["config"],
    "args": ["--data.init_args.batch_size=64", *SIZES["grounding"]["args"][1:]],
}

PHASES = ("data", "sample", "evaluate", "rewards", "update")


def cli_args(size: str, path: str, device: str, max_steps: int, workers: int) -> list[str]:
    spec = SIZES[size]
    args = ["--config", str(ROOT / spec["config"]), *spec["args"]]
    args += [
        f"--trainer.max_steps={max_steps}",
        "--trainer.max_time=null",
        "--trainer.logger=false",
        "--trainer.enable_checkpointing=false",
        "--trainer.enable_progress_bar=false",
        "--trainer.callbacks=[]",
        "--trainer.limit_val_batches=0",
        "--trainer.val_check_interval=null",
        "--trainer.check_val_every_n_epoch=1",
        "--model.init_args.export_path=null",
        f"--data.init_args.num_workers={workers}",
    ]
    if device == "cpu":
        args += ["--trainer.accelerator=cpu", "--trainer.precision=32-true"]
    else:
        args += ["--trainer.accelerator=gpu", "--trainer.devices=1", "--trainer.precision=bf16-mixed"]
    # the evaluator's inference options: none on today's and the fast path, FAST_EVAL_OPTIONS on fast_eval
    inference = {"fast_eval": FAST_EVAL_OPTIONS, "fast_graph": FAST_GRAPH_OPTIONS}.get(path)
    inference = json.dumps(inference) if inference else "null"
    args += [f"--model.init_args.evaluator_inference={inference}"]
    if path == "today":
        group = 8 if size.startswith("grounding") else 4
        args += [
            "--model.init_args.sampler.batch_size=1",
            f"--model.init_args.update.micro_batch_size={group}",
        ]
    elif path in ("fast", "fast_eval", "fast_graph"):
        args += ["--data.init_args.context_only=true"]
        if device != "cpu":
            args += ["--model.init_args.compile_blocks=true"]
    else:
        raise ValueError(f"unknown path {path!r}; choose today, fast, fast_eval or fast_graph")
    return args


# the fast path with the 3D evaluator's inference options (GRPOModule's evaluator_inference, the fields of
# rlwg.evaluators.tiny_geometry.InferenceOptions), as configs/grounding.yaml sets them: channels-last
# convolutions, compiled network and Gauss-Newton stage, the trunk at the trainer's precision
FAST_EVAL_OPTIONS = {"channels_last": True, "compile_net": True, "compile_refine": True}
# and the geometry after the network captured as one CUDA graph per shape (InferenceOptions.cuda_graph)
FAST_GRAPH_OPTIONS = {**FAST_EVAL_OPTIONS, "cuda_graph": True}


class IterationTimer(Callback):
    """A Lightning callback: wall time of each iteration, the wait for its batch, the module's phases."""

    def __init__(self):
        super().__init__()
        self.rows: list[dict] = []
        self._end = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if pl_module.device.type == "cuda":
            torch.cuda.synchronize(pl_module.device)
        now = time.perf_counter()
        self._data = (now - self._end) if self._end is not None else float("nan")
        self._start = now

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if pl_module.device.type == "cuda":
            torch.cuda.synchronize(pl_module.device)
        now = time.perf_counter()
        m = trainer.callback_metrics
        row = {
            "iteration_s": now - self._start,
            "data": self._data,
            **{p: float(m[f"sec/{p}"]) for p in PHASES[1:] if f"sec/{p}" in m},
            "rollouts": int(batch["frames"].shape[0]) * pl_module.hparams.group_size,
            "reward": float(m.get("reward/sum/mean", float("nan"))),
        }
        if "peak_mem_gb" in m:
            row["peak_mem_gb"] = float(m["peak_mem_gb"])
        self.rows.append(row)
        self._end = time.perf_counter()


def counted_flops(module, batch_shape: tuple[int, ...], num_frames: int, device: torch.device) -> dict:
    """FLOPs of one world-model forward and one evaluator call on one rollout, counted by PyTorch."""
    from torch.utils.flop_counter import FlopCounterMode

    from rlwg.diffusion import predict

    module.to(device)  # after fit, Lightning may have moved some parts back to the CPU
    wm = module.world_model
    H, W = batch_shape[-2:]
    latent = torch.randn(1, *wm.latent_shape(num_frames, H, W), device=device)
    ctx = latent[:, :, :1]
    actions = torch.zeros(1, num_frames - 1, 6, device=device)
    with torch.no_grad(), FlopCounterMode(display=False) as fwd:
        predict(wm, latent, 0.5, ctx, actions)
    out = {"world_model_forward": fwd.get_total_flops()}
    video = torch.rand(1, num_frames, 3, H, W, device=device)
    with torch.no_grad(), FlopCounterMode(display=False) as ev:
        module.evaluate(video)
    out["evaluator_call"] = ev.get_total_flops()
    return out


def matmul_rate(device: torch.device) -> dict:
    """Measured dense matmul rate of this device (bf16 on CUDA, fp32 on the CPU), FLOP/s."""
    n, dtype, reps = (8192, torch.bfloat16, 20) if device.type == "cuda" else (1024, torch.float32, 5)
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(2):
        a @ b
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        a @ b
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return {
        "dtype": str(dtype).replace("torch.", ""),
        "n": n,
        "flops_per_s": 2 * n**3 / statistics.median(times),
    }


def run_path(size: str, path: str, device: str, iters: int, warmup: int, workers: int) -> dict:
    from rlwg.fit import build_cli

    cli = build_cli(cli_args(size, path, device, warmup + iters, workers))  # what python -m rlwg.fit builds
    timer = IterationTimer()
    cli.trainer.callbacks.append(timer)
    if device != "cpu":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    total = time.perf_counter() - t0
    module, h, o = cli.model, cli.model.hparams, cli.model.options
    rows = timer.rows[warmup:]
    if not rows:
        raise RuntimeError(f"{path}: no timed iteration ({len(timer.rows)} ran, warmup {warmup})")
    med = {k: statistics.median(r[k] for r in rows) for k in ("iteration_s", *PHASES[1:]) if k in rows[0]}
    data = [r["data"] for r in rows if r["data"] == r["data"]]
    med["data"] = statistics.median(data) if data else 0.0
    N = rows[0]["rollouts"]
    step_wall = med["iteration_s"] + med["data"]
    result = {
        "path": path,
        "size": size,
        "rollouts_per_iteration": N,
        "num_steps": o.sampler.num_steps,
        "trained_steps": int(round(o.update.timestep_fraction * o.sampler.num_steps)),
        "group_size": h.group_size,
        "iterations_timed": len(rows),
        "warmup": warmup,
        "fit_wall_s": total,
        "median_s": med,
        "rollouts_per_s": N / step_wall,
        "iterations": rows,
        "cli_args": cli_args(size, path, device, warmup + iters, workers),
    }
    # Lightning hands the module back on the CPU after fit: the device is the one the run was asked for
    dev = torch.device("cuda", 0) if device != "cpu" else torch.device("cpu")
    if dev.type == "cuda":
        result["peak_mem_gb"] = torch.cuda.max_memory_allocated(dev) / 2**30
    result["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    batch = next(iter(cli.datamodule.train_dataloader()))
    T = batch["actions"].shape[1] + 1
    try:  # FLOPs do not depend on compilation: count them on the eager code
        with torch.compiler.set_stance("force_eager"):
            flops = counted_flops(module, tuple(batch["frames"].shape), T, dev)
    except Exception as err:  # the timings stand without a FLOP count; say why
        print(f"[grpo_throughput] FLOP count failed: {err!r}", file=sys.stderr)
        flops = {"world_model_forward": float("nan"), "evaluator_call": float("nan")}
    S, S_train = o.sampler.num_steps, result["trained_steps"]
    F = flops["world_model_forward"]
    ref = 1 if o.update.kl_beta > 0 else 0
    result["flops"] = {
        **flops,
        "sample": S * N * F,
        # forward + backward (2x the forward) of the policy, plus the reference forward for the KL
        "update": S_train * N * (3 + ref) * F,
        "evaluate": N * flops["evaluator_call"],
    }
    result["flops"]["iteration"] = sum(result["flops"][p] for p in ("sample", "update", "evaluate"))
    return result


def add_rates(result: dict, rate: float) -> None:
    fl, med = result["flops"], result["median_s"]
    result["floor_s"] = fl["iteration"] / rate
    result["mfu"] = {p: fl[p] / (med[p] * rate) for p in ("sample", "update", "evaluate") if med.get(p)}
    result["mfu"]["iteration"] = fl["iteration"] / ((med["iteration_s"] + med["data"]) * rate)


def table(results: list[dict], rate: dict, hardware: str) -> str:
    lines = [
        f"GRPO iteration throughput on {hardware}; matmul {rate['dtype']} "
        f"{rate['flops_per_s'] / 1e12:.1f} TFLOP/s (measured)",
        "",
        "| path | size | rollouts/iter | rollouts/s | iter s | data | sample | evaluate | rewards | update "
        "| floor s | MFU sample | MFU update | MFU iter | peak mem GB |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        m, u = r["median_s"], r.get("mfu", {})
        mem = r.get("peak_mem_gb", r.get("peak_rss_gb", float("nan")))
        lines.append(
            f"| {r['path']} | {r['size']} | {r['rollouts_per_iteration']} | {r['rollouts_per_s']:.1f} | "
            f"{m['iteration_s'] + m['data']:.3f} | {m['data']:.3f} | {m.get('sample', 0):.3f} | "
            f"{m.get('evaluate', 0):.3f} | {m.get('rewards', 0):.3f} | {m.get('update', 0):.3f} | "
            f"{r['floor_s']:.4f} | {u.get('sample', 0):.1%} | {u.get('update', 0):.1%} | "
            f"{u.get('iteration', 0):.1%} | {mem:.2f} |"
        )
    by = {r["path"]: r for r in results}
    if "today" in by and "fast" in by:
        lines.append("")
        lines.append(
            f"fast / today rollouts/s: {by['fast']['rollouts_per_s'] / by['today']['rollouts_per_s']:.2f}x"
        )
    for a, b in (("fast_eval", "fast"), ("fast_graph", "fast_eval")):
        if a in by and b in by:
            lines.append(f"{a} / {b} rollouts/s: {by[a]['rollouts_per_s'] / by[b]['rollouts_per_s']:.2f}x")
    return "\n".join(lines)


def hardware_name(device: str) -> str:
    if device != "cpu":
        return torch.cuda.get_device_name(0)
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def side_by_side(args, copies: int) -> dict:
    """``copies`` processes of the fast path at once; each one's rollouts/s from its own JSON."""
    outs = [Path(args.out or "/tmp/tp.json").with_suffix(f".child{i}.json") for i in range(copies)]
    cmd = [
        sys.executable,
        __file__,
        "--size",
        args.size,
        "--device",
        args.device,
        "--paths",
        "fast",
        "--iters",
        str(args.iters),
        "--warmup",
        str(args.warmup),
        "--workers",
        str(args.workers),
    ]
    procs = [subprocess.Popen([*cmd, "--out", str(o), "--quiet"]) for o in outs]
    codes = [p.wait() for p in procs]
    rates = [json.loads(o.read_text())["results"][0]["rollouts_per_s"] for o, c in zip(outs, codes) if c == 0]
    return {"copies": copies, "exit_codes": codes, "rollouts_per_s": rates}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", choices=tuple(SIZES), default="demo")
    p.add_argument(
        "--paths", default="today,fast", help="comma-separated: today, fast, fast_eval, fast_graph"
    )
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--iters", type=int, default=3, help="timed iterations per path")
    p.add_argument("--warmup", type=int, default=1, help="untimed first iterations per path (compilation)")
    p.add_argument("--workers", type=int, default=2, help="data loader workers")
    p.add_argument("--side-by-side", type=int, default=0, help="also run this many fast-path copies at once")
    p.add_argument("--out", default=None, help="write the JSON here")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    device = torch.device(args.device if args.device != "cuda" else "cuda:0")
    hardware = hardware_name(args.device)
    rate = matmul_rate(device)
    results = []
    failed = {}
    for path in [x.strip() for x in args.paths.split(",") if x.strip()]:
        try:
            r = run_path(args.size, path, args.device, args.iters, args.warmup, args.workers)
        except Exception as err:  # the other paths' figures stand; the JSON says why this one has none
            print(f"[grpo_throughput] path {path} failed: {err!r}", file=sys.stderr)
            failed[path] = f"{type(err).__name__}: {err}"[:1000]
            continue
        add_rates(r, rate["flops_per_s"])
        results.append(r)
    out = {
        "benchmark": "grpo_throughput",
        "hardware": hardware,
        "device": args.device,
        "torch": torch.__version__,
        "matmul": rate,
        "results": results,
        "rollouts_per_s": {r["path"]: r["rollouts_per_s"] for r in results},
        "failed_paths": failed,
    }
    by = out["rollouts_per_s"]
    if "today" in by and "fast" in by:
        out["speedup_fast_over_today"] = by["fast"] / by["today"]
    for name in ("fast_eval", "fast_graph"):
        if "today" in by and name in by:
            out[f"speedup_{name}_over_today"] = by[name] / by["today"]
    if args.side_by_side:
        out["side_by_side"] = side_by_side(args, args.side_by_side)
        alone = by.get("fast")
        if alone and out["side_by_side"]["rollouts_per_s"]:
            out["side_by_side"]["fraction_of_alone"] = [
                r / alone for r in out["side_by_side"]["rollouts_per_s"]
            ]
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=2))
    if not args.quiet:
        print(table(results, rate, hardware))
        if "side_by_side" in out:
            print(f"\nside by side: {json.dumps(out['side_by_side'])}")
    return out


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
