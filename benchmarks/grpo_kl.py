"""How far the policy moves per GRPO iteration under each KL form (``kl_form``), same model, data and noise.

Runs ``--iters`` iterations of the library's ``GRPOModule.grpo_iteration`` from the shipped SFT model once
per form (``transition``: the exact KL of the two Gaussian transitions; ``flow_grpo``: Flow-GRPO's per-step
form, ``|dt|`` times it; see ``rlwg.training.grpo_loss``) with the same ``kl_beta``, and records per
iteration what the update logs (``kl/transition``, ``kl/flow_grpo``, mean ``|mu_theta - mu_ref|``, clip
fraction, gradient norm) and, after the update, the norms of the KL term's gradient and of the surrogate's
gradient at the first trained step (``GRPOStepLoss`` on that iteration's rollouts): where the KL's share
grows to dominate, the anchor holds the policy. The module is ``configs/grpo.yaml``'s (4 contexts x G 4,
10 steps, 3 trained) unless ``--config grounding``; a table is printed and ``--out`` writes the JSON::

    python benchmarks/grpo_kl.py --iters 6 --beta 0.04 --out /tmp/grpo_kl.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

from torch.utils.data import default_collate  # noqa: E402

from rlwg.data.synthetic import SyntheticDataModule  # noqa: E402
from rlwg.evaluators.proxy_video import ProxyVideoQuality  # noqa: E402
from rlwg.training.grpo import GRPOModule  # noqa: E402

CONFIGS = {"demo": ROOT / "configs" / "grpo.yaml", "grounding": ROOT / "configs" / "grounding.yaml"}
SKIP = {"export_path", "compile_blocks", "reference_model", "start_iteration"}


def build(config: str, kl_form: str, beta: float, lr: float | None) -> GRPOModule:
    init = dict(yaml.safe_load(CONFIGS[config].read_text())["model"]["init_args"])
    init.pop("video_evaluator")
    init = {k: v for k, v in init.items() if k not in SKIP}
    update = {**init.get("update", {}), "kl_form": kl_form, "kl_beta": beta}
    if lr is not None:
        update["lr"] = lr
    init["update"] = update
    return GRPOModule(**init, video_evaluator=ProxyVideoQuality())


def contexts(config: str) -> dict:
    data = yaml.safe_load(CONFIGS[config].read_text())["data"]["init_args"]
    n = min(int(data.get("batch_size", 4)), 16)
    dm = SyntheticDataModule(regime="seen", num_train=n, num_val=1, num_eval=1, batch_size=n)
    ds = dm.dataset("seen", "train")
    return default_collate([ds[i] for i in range(n)])


def term_gradients(module: GRPOModule, out) -> dict[str, float]:
    """Norms of the gradients of the surrogate alone and of beta KL alone at the first trained step."""
    traj, N = out.traj, out.traj.video.shape[0]
    rows, k = torch.arange(N), torch.zeros(N, dtype=torch.long)
    params = module.policy_parameters()
    loss_fn = module.step_loss
    terms = loss_fn(module.world_model, traj, k, rows, out.advantages, module.reference_mean)
    beta = loss_fn.beta
    kl = terms.kl_ref
    # the KL part is recomputed with its graph: terms.kl_* are detached diagnostics
    full = terms.loss.sum()
    g_full = torch.autograd.grad(full, params, retain_graph=True, allow_unused=True)
    loss_fn.beta = 0.0
    try:
        surrogate = loss_fn(module.world_model, traj, k, rows, out.advantages).loss.sum()
    finally:
        loss_fn.beta = beta
    g_sur = torch.autograd.grad(surrogate, params, allow_unused=True)
    flat = lambda gs: torch.cat([g.flatten() for g in gs if g is not None])  # noqa: E731
    gf, gs = flat(g_full), flat(g_sur)
    return {
        "grad_surrogate": gs.norm().item(),
        "grad_kl": (gf - gs).norm().item(),
        "kl_term": (beta * kl).mean().item(),
    }


def run(config: str, kl_form: str, beta: float, iters: int, lr: float | None) -> list[dict]:
    torch.manual_seed(0)
    module = build(config, kl_form, beta, lr)
    opt = module.configure_optimizers()
    batch = contexts(config)
    rows = []
    for it in range(iters):
        out = module.grpo_iteration(batch, it, opt, backward=lambda loss: loss.backward())
        row = {
            "iteration": it,
            **{k: out.diag[k] for k in ("kl/transition", "kl/flow_grpo", "delta_mu", "clip_frac")},
        }
        row["grad_norm"] = float(out.grad_norm)
        row["reward"] = module.rewards.weighted_sum(out.scores)[out.valid].mean().item()
        row.update(term_gradients(module, out))
        rows.append(row)
        print(
            f"{kl_form} {it}: " + " ".join(f"{k}={v:.3g}" for k, v in row.items() if k != "iteration"),
            flush=True,
        )
    return rows


def table(res: dict) -> str:
    cols = ("kl/transition", "kl/flow_grpo", "delta_mu", "clip_frac", "grad_surrogate", "grad_kl")
    lines = [
        "| kl_form | iteration | " + " | ".join(cols) + " | KL share of the gradient |",
        "|---|---:|" + "---:|" * (len(cols) + 1),
    ]
    for form, rows in res.items():
        for r in rows:
            share = r["grad_kl"] / max(r["grad_kl"] + r["grad_surrogate"], 1e-30)
            lines.append(
                f"| {form} | {r['iteration']} | "
                + " | ".join(f"{r[c]:.3g}" for c in cols)
                + f" | {share:.1%} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", choices=tuple(CONFIGS), default="demo")
    p.add_argument("--iters", type=int, default=6)
    p.add_argument("--beta", type=float, default=0.04)
    p.add_argument("--lr", type=float, default=None, help="override the config's lr")
    p.add_argument("--forms", default="transition,flow_grpo")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = {form: run(args.config, form, args.beta, args.iters, args.lr) for form in args.forms.split(",")}
    out = {
        "benchmark": "grpo_kl",
        "hardware": f"{platform.processor() or platform.machine()} CPU, {args.threads} threads",
        "config": args.config,
        "beta": args.beta,
        "results": res,
    }
    print(table(res))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
