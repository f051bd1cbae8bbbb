"""Peak GPU memory of one GRPO update versus the number of trained timesteps (issue 8).

``GRPOModule.update_policy`` backpropagates each trained step as soon as its loss exists, so only one
step's graph is alive and the peak should not grow with the number of trained steps. The naive
update (the paper's description: keep the graph of every trained step, backpropagate the summed
loss once) is measured beside it; its peak grows linearly until the card runs out of memory.

For each count ``k`` of trained steps: one rollout batch (``G`` rollouts of one context, the SDE
sampler, the proxy video reward), then the update with ``k`` trained steps, and the optimizer step.
Reported: peak memory allocated during the update above what was allocated before it (parameters,
optimizer state, the stored trajectory), the absolute peak, and the update's seconds. Both
variants give the same gradient (checked here on the first size, relative difference printed).

    python benchmarks/grpo_memory.py --out benchmarks/results/grpo_memory.json         # CUDA
    python benchmarks/grpo_memory.py --tiny --out /tmp/grpo_memory.json                # CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch
from torch.utils.data import default_collate

from rlwg.data.synthetic import SyntheticSequenceDataset
from rlwg.evaluators.proxy_video import ProxyVideoQuality
from rlwg.rewards.advantage import group_advantages
from rlwg.training.grpo import GRPOModule
from rlwg.training.grpo_loss import trained_steps


def naive_update(module: GRPOModule, traj, advantages, valid, steps) -> None:
    """Every trained step's loss (the library's ``GRPOStepLoss``) in one graph, one backward at the end
    (memory grows with ``k``)."""
    N, S_train = steps.shape
    rows = torch.arange(N, device=steps.device)
    reference = module.reference_mean if module.options.update.kl_beta > 0 else None
    total = 0.0
    for j in range(S_train):
        terms = module.step_loss(module.world_model, traj, steps[:, j], rows, advantages, reference)  # (N,)
        total = total + torch.where(valid, terms.loss, torch.zeros_like(terms.loss)).sum() / (N * S_train)
    total.backward()


def measure(module, opt, traj, advantages, valid, steps, variant, device, autocast) -> dict:
    opt.zero_grad(set_to_none=True)
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.empty_cache()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    try:
        with autocast():
            if variant == "per_step":
                module.update_policy(traj, advantages, valid, steps, backward=torch.Tensor.backward)
            else:
                naive_update(module, traj, advantages, valid, steps)
    except torch.OutOfMemoryError:
        opt.zero_grad(set_to_none=True)
        return {"oom": True}
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    grads = [p.grad.detach().float().clone() for p in module.policy_parameters() if p.grad is not None]
    opt.step()
    out = {"oom": False, "seconds": seconds, "grads": grads}
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated()
        out.update(peak_gib=peak / 2**30, update_gib=(peak - base) / 2**30)
    return out


def fsdp_iterations(args, num_iterations: int = 3) -> list[dict]:
    """Whole GRPO iterations through Lightning with ``ModelParallelStrategy`` (FSDP2 over a 1-GPU mesh,
    bf16 parameters, fp32 reduction): the logged seconds and peak memory of each."""
    import lightning as L
    from lightning.pytorch.strategies import ModelParallelStrategy
    from torch.utils.data import DataLoader

    class Record(L.Callback):
        def __init__(self):
            self.rows = []

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            m = trainer.callback_metrics
            keys = ("sec_per_iter", "peak_mem_gb", "grad_norm", "kl_ref", "ratio_mean", "reward/video/mean")
            self.rows.append({k: float(m[k]) for k in keys if k in m})

    module = GRPOModule(
        world_model=args.preset,
        geometry_evaluator=None,
        video_evaluator=ProxyVideoQuality(),
        rewards=["video"],
        group_size=args.group_size,
        sampler={"num_steps": args.num_steps},
        activation_checkpointing=args.checkpointing,
    )
    record = Record()
    trainer = L.Trainer(
        accelerator="cuda",
        devices=1,
        strategy=ModelParallelStrategy(data_parallel_size=1, tensor_parallel_size=1),
        max_steps=num_iterations,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[record],
    )
    data = SyntheticSequenceDataset(
        "seen", "train", num_iterations, height=args.size, width=args.size, num_frames=args.frames
    )
    trainer.fit(module, DataLoader(data, batch_size=1))
    return record.rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="ActionDiT_B")
    parser.add_argument("--group-size", type=int, default=8)
    parser.add_argument("--num-steps", type=int, default=35)
    parser.add_argument("--trained", type=int, nargs="+", default=[1, 3, 7, 14, 21, 35])
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--frames", type=int, default=13)
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--tiny", action="store_true", help="CPU smoke run: ActionDiT_CPU, 32 x 32, 4 steps")
    parser.add_argument("--fsdp", action="store_true", help="also run whole iterations under FSDP2 (CUDA)")
    parser.add_argument("--checkpointing", action="store_true", help="activation checkpointing in --fsdp")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if args.tiny:
        args.preset, args.group_size, args.num_steps, args.trained, args.size = (
            "ActionDiT_CPU",
            2,
            4,
            [1, 4],
            32,
        )
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    use_bf16 = args.bf16 and device.type == "cuda"

    def autocast():
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16)

    data = SyntheticSequenceDataset(
        "seen", "train", 1, height=args.size, width=args.size, num_frames=args.frames
    )
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in default_collate([data[0]]).items()}
    rows = []
    first_grads = {}
    skip_naive = False
    for k in args.trained:
        torch.manual_seed(0)
        module = GRPOModule(
            world_model=args.preset,
            geometry_evaluator=None,
            video_evaluator=ProxyVideoQuality(),
            rewards=["video"],
            group_size=args.group_size,
            sampler={"num_steps": args.num_steps},
            update={"timestep_fraction": k / args.num_steps},
        ).to(device)
        opt = module.configure_optimizers()
        with autocast():
            traj = module.sample(batch, args.group_size, module.context_seeds(batch, 0, 0))
        scores = module.rewards(traj, batch, module.evaluate(traj.video))
        advantages, _ = group_advantages(scores, args.group_size, module.rewards.weights)
        advantages = advantages.to(device)
        valid = torch.isfinite(scores["video"]).to(device)
        steps = trained_steps(args.num_steps, k / args.num_steps, advantages.shape[0]).to(device)
        assert steps.shape[1] == k, (steps.shape, k)
        state = {n: p.detach().clone() for n, p in module.world_model.state_dict().items()}
        row = {"trained_steps": k}
        for variant in ("per_step", "naive"):
            if variant == "naive" and skip_naive:
                row[variant] = {"oom": True, "skipped": True}
                continue
            module.world_model.load_state_dict(state)
            result = measure(module, opt, traj, advantages, valid, steps, variant, device, autocast)
            if result["oom"]:
                skip_naive = skip_naive or variant == "naive"
            else:
                grads = result.pop("grads")
                first_grads.setdefault(k, {})[variant] = grads
            row[variant] = result
        if len(first_grads.get(k, {})) == 2:
            a = torch.cat([g.flatten() for g in first_grads[k]["per_step"]])
            b = torch.cat([g.flatten() for g in first_grads[k]["naive"]])
            row["grad_rel_diff"] = ((a - b).norm() / b.norm().clamp_min(1e-30)).item()
        first_grads.pop(k, None)
        rows.append(row)
        del module, opt, traj
        if device.type == "cuda":
            torch.cuda.empty_cache()

    info = {
        "device": torch.cuda.get_device_name() if device.type == "cuda" else platform.processor() or "cpu",
        "torch": torch.__version__,
        "preset": args.preset,
        "group_size": args.group_size,
        "num_steps": args.num_steps,
        "resolution": [args.frames, args.size, args.size],
        "bf16_autocast": use_bf16,
        "rows": rows,
    }
    if args.fsdp and device.type == "cuda":
        info["fsdp_iterations"] = fsdp_iterations(args)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(info, f, indent=2)
    print(f"{info['device']}  {args.preset}  G={args.group_size}  S={args.num_steps}  bf16={use_bf16}")
    head = (
        ("k", 4),
        ("per-step GiB", 13),
        ("naive GiB", 10),
        ("per-step s", 11),
        ("naive s", 8),
        ("grad rel diff", 14),
    )
    print(" ".join(f"{name:>{width}}" for name, width in head))
    for r in rows:

        def cell(v, key, fmt):
            if v.get("oom"):
                return "OOM"
            return format(v[key], fmt) if key in v else "-"

        print(
            f"{r['trained_steps']:>4} {cell(r['per_step'], 'update_gib', '.2f'):>13} "
            f"{cell(r['naive'], 'update_gib', '.2f'):>10} {cell(r['per_step'], 'seconds', '.2f'):>11} "
            f"{cell(r['naive'], 'seconds', '.2f'):>8} {r.get('grad_rel_diff', float('nan')):>14.2e}"
        )
    for i, r in enumerate(info.get("fsdp_iterations", [])):
        print(f"FSDP2 iteration {i}: " + ", ".join(f"{k} {v:.4g}" for k, v in r.items()))


if __name__ == "__main__":
    main()
