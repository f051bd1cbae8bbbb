"""Does a step along the estimated GRPO update lower the expected T of fresh rollouts on held-out contexts?

Issue 28's direction check. A higher per-rollout ``r2`` (``benchmarks/grpo_snr.py``) of a biased update can
still point the wrong way, so the update itself is tested:

1. ``estimate``: ``K`` batches of the configuration (``configs/grpo.yaml``'s module, the 4 training
   contexts x G, fresh noise per batch, the same noise stream 11 as ``grpo_snr.py record``) give the summed
   update direction ``d = -1/(K N S) sum_b sum_i A_i sum_k grad log p_k,i`` of one advantage lever over one
   set of trained parameters, at the SFT weights (where the ratio is 1, so this is the exact gradient of
   eq. 11). On the *same* rollouts, ``--nulls`` directions with the null control's random advantages
   (``rlwg.rewards.source_advantages("random")``) are accumulated alike: the same rollouts, the same
   trained steps, only the advantages differ. The sums of the even and odd batches are kept apart, so the
   cosine of the two halves says how much of ``d`` repeats from batch to batch.
2. ``check``: the policy is moved ``theta - alpha d / ||d||`` (``alpha = n lr sqrt(P)``: the length of
   ``n`` Adam steps of ``lr`` on ``P`` trained parameters; ``--kind sign`` moves ``n lr sign(d)``, Adam's
   first-step direction instead) and held-out contexts (the ``val`` split of ``--regime``, never trained on)
   are rolled out with the same seeds before and after. The paired difference in T (and R, the summed
   reward, the readable share) per context, its mean and 95 % t-interval over contexts, for the GRPO
   direction, each null, and GRPO minus the nulls' mean.

The check passes when the GRPO step lowers T with an interval clear of 0 and by more than the null steps.

    python benchmarks/grpo_direction.py estimate --out runs/direction/base --batches 32
    python benchmarks/grpo_direction.py estimate --out runs/direction/best --batches 32 --sde-steps 3 \\
        --advantage "leave-one-out, batch floor" --params "action pathway + adaLN"
    python benchmarks/grpo_direction.py check runs/direction/base runs/direction/best --contexts 16 \\
        --json benchmarks/results/grpo_direction_cpu.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from grpo_snr import (  # noqa: E402
    ADVANTAGE_LEVERS,
    PARAMETER_LEVERS,
    _advantages,
    parameter_group,
    probe_module,
    t_quantile,
)

NOISE_STREAM = 11  # the training batches' noise (grpo_snr.py record's default: training draws 0)
NULL_STREAM = 19  # the null advantages' seeds (mix_seed(seed, 19, batch, j))
HELDOUT_STREAM = 20  # the held-out rollouts' noise, the same before and after every step


def _module(record: dict):
    """The probe module of a run's configuration (``grpo_snr.probe_module``)."""
    return probe_module(record["world_model"], record["sde_steps"], record["eta"], record["group_size"])


def _trained(module, lever: str) -> list[tuple[str, torch.nn.Parameter]]:
    if lever not in PARAMETER_LEVERS or "lora" in PARAMETER_LEVERS[lever]:
        choices = [k for k, v in PARAMETER_LEVERS.items() if "lora" not in v]
        raise SystemExit(f"--params must be one of {choices}, got {lever!r}")
    groups = set(PARAMETER_LEVERS[lever])
    named = [(n, p) for n, p in module.world_model.named_parameters() if parameter_group(n) in groups]
    for _, p in module.world_model.named_parameters():
        p.requires_grad_(False)
    for _, p in named:
        p.requires_grad_(True)
    return named


def cmd_estimate(args) -> None:
    """Accumulate the GRPO and null directions over ``--batches`` batches (resumable: ``state.pt``)."""
    from grpo_signal import batch_contexts, training_pool

    from rlwg.diffusion import recompute_transition, transition_log_prob
    from rlwg.rewards import source_advantages
    from rlwg.seeds import mix_seed
    from rlwg.training.grpo_loss import trained_steps

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = {
        "world_model": args.world_model,
        "sde_steps": args.sde_steps,
        "eta": args.eta,
        "group_size": args.group_size,
        "advantage": args.advantage,
        "params": args.params,
        "nulls": args.nulls,
        "train_contexts": args.train_contexts,
    }
    state_path = out / "state.pt"
    state = torch.load(state_path, weights_only=False) if state_path.exists() else None
    if state is not None and state["config"] != config:
        raise SystemExit(f"{out} holds a run of {state['config']}; give a fresh --out for {config}")
    module = _module(config)
    named = _trained(module, args.params)
    params = [p for _, p in named]
    o, G = module.options, module.hparams.group_size
    steps = trained_steps(o.sampler.num_steps, o.update.timestep_fraction, 1)[0].tolist()
    meta = {  # what grpo_snr's advantage levers read
        "group_size": G,
        "unreadable_weight": o.advantage.unreadable_weight,
        "clip_max": o.advantage.clip_max,
        "weights": dict(module.rewards.weights),
    }
    if args.advantage not in ADVANTAGE_LEVERS:
        raise SystemExit(f"--advantage must be one of {list(ADVANTAGE_LEVERS)}, got {args.advantage!r}")
    names = ["grpo"] + [f"null{j}" for j in range(args.nulls)]
    if state is None:
        zeros = {n: [torch.zeros_like(p, dtype=torch.float64) for p in params] for n in names}
        state = {
            "config": config,
            "batches": 0,
            "halves": {h: {n: [z.clone() for z in zeros[n]] for n in names} for h in ("even", "odd")},
            "param_names": [n for n, _ in named],
            "trained_steps": steps,
            "lr": o.update.lr,
            "T_mean": [],
            "unreadable": [],
            "seconds": [],
            "host": platform.machine(),
            "threads": args.threads,
            "meta": meta,
        }
    pool = training_pool(args.train_contexts)
    while state["batches"] < args.batches:
        b = state["batches"]
        t0 = time.perf_counter()
        train = batch_contexts(pool, b)
        traj = module.sample(train, G, module.context_seeds(train, NOISE_STREAM, b))
        scores = module.rewards(traj, train, module.evaluate(traj.video))
        finite = torch.isfinite(traj.video).flatten(1).all(1)
        record = {"scores": {k: v.detach().double() for k, v in scores.items()}, "finite_video": finite}
        A, trained = _advantages(meta, record)[args.advantage]
        N, S = traj.video.shape[0], len(steps)
        advantages = {"grpo": A * trained}
        for j in range(args.nulls):
            seed = mix_seed(o.sampler.seed, NULL_STREAM, b, j)
            advantages[f"null{j}"] = source_advantages("random", A, trained, G, seed).double() * trained
        acc = state["halves"]["even" if b % 2 == 0 else "odd"]
        rows = torch.arange(N)
        for k in steps:
            mean, std = recompute_transition(module.world_model, traj, k, rows)
            lp = transition_log_prob(traj.states[k + 1], mean, std)  # (N,)
            lp = torch.where(finite, lp, torch.zeros_like(lp))
            for j, n in enumerate(names):
                w = advantages[n].float() / (N * S)
                grads = torch.autograd.grad(
                    -(w * lp).sum(), params, retain_graph=j < len(names) - 1, allow_unused=True
                )
                for a, g in zip(acc[n], grads):
                    if g is not None:  # a parameter the trained steps do not reach
                        a += g.double()
        T = -record["scores"]["trans"]
        state["T_mean"].append(float(T[torch.isfinite(T)].mean()))
        state["unreadable"].append(int((~torch.isfinite(T)).sum()))
        state["seconds"].append(time.perf_counter() - t0)
        state["batches"] = b + 1
        torch.save(state, state_path.with_suffix(".tmp"))
        state_path.with_suffix(".tmp").replace(state_path)
        print(f"batch {b}: {state['seconds'][-1]:.1f} s, T mean {state['T_mean'][-1]:.2f}", flush=True)


def _flat(tensors: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.flatten() for t in tensors])


def directions(state: dict) -> dict[str, dict]:
    """Each direction's summed vector and the cosine of its even- and odd-batch halves."""
    out = {}
    K = state["batches"]
    for n in state["halves"]["even"]:
        even, odd = _flat(state["halves"]["even"][n]), _flat(state["halves"]["odd"][n])
        cos = float(even @ odd / (even.norm() * odd.norm()).clamp_min(1e-300))
        out[n] = {"vector": (even + odd) / K, "half_cosine": cos}
    return out


def _heldout(module, batch: dict, G: int, chunk: int) -> dict[str, torch.Tensor]:
    """Per-rollout T, R and summed reward ``(B, G)`` of ``G`` rollouts per held-out context (fixed seeds;
    NaN where unreadable)."""
    seeds = module.context_seeds(batch, HELDOUT_STREAM, 0)
    cols: dict[str, list] = {"T": [], "logT": [], "R": [], "sum": []}
    B = batch["frames"].shape[0]
    for s in range(0, B, chunk):
        part = {k: v[s : s + chunk] if torch.is_tensor(v) else v for k, v in batch.items()}
        with torch.no_grad():
            traj = module.sample(part, G, seeds[s : s + chunk])
            scores = module.rewards(traj, part, module.evaluate(traj.video))
        cols["T"].append(-scores["trans"].double())
        cols["logT"].append(torch.log((-scores["trans"].double()).clamp_min(1e-6)))
        cols["R"].append(-scores["rot"].double())
        cols["sum"].append(module.rewards.weighted_sum(scores).double())
    return {k: torch.cat(v).reshape(B, G) for k, v in cols.items()}


def paired(delta: dict[str, torch.Tensor], ok: torch.Tensor) -> dict[str, dict]:
    """Mean over contexts of the per-context mean change ``delta`` (``(B, G)`` per key; only rollouts
    readable before and after, ``ok``), with a 95 % t-interval over contexts."""
    res = {}
    for key in ("T", "logT", "R", "sum"):
        d = torch.where(ok, delta[key], torch.zeros_like(delta[key]))
        per_ctx = (d.sum(1) / ok.sum(1).clamp_min(1))[ok.any(1)]
        res[key] = _interval(per_ctx)
    return res


def _interval(x: torch.Tensor) -> dict:
    n = x.numel()
    mean = float(x.mean())
    half = t_quantile(n - 1) * float(x.std()) / math.sqrt(n) if n > 1 else math.inf
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "n": n}


def cmd_check(args) -> dict:
    """Step along each recorded direction and roll the held-out contexts out before and after; the
    parameters are put back after every step."""
    from torch.utils.data import default_collate

    from rlwg.data.synthetic import SyntheticDataModule

    torch.set_num_threads(args.threads)
    dm = SyntheticDataModule(regime="seen", num_train=4, num_val=args.contexts, num_eval=4, batch_size=4)
    dataset = dm.dataset(args.regime, "val")
    batch = default_collate([dataset[i] for i in range(len(dataset))])
    report = {"host": platform.machine(), "threads": args.threads, "regime": args.regime, "runs": {}}
    for run in args.runs:
        state = torch.load(Path(run) / "state.pt", weights_only=False)
        module = _module(state["config"])
        named = dict(module.world_model.named_parameters())
        params = [named[n] for n in state["param_names"]]
        theta0 = [p.detach().clone() for p in params]
        P = sum(p.numel() for p in params)
        G = args.rollouts
        t0 = time.perf_counter()
        before = _heldout(module, batch, G, args.chunk)
        dirs = directions(state)
        rows = []
        for kind in args.kind:
            for n_steps in args.sizes:
                changes = {}
                for name, d in dirs.items():
                    vec = d["vector"]
                    if kind == "grad":
                        delta = -n_steps * state["lr"] * math.sqrt(P) * vec / vec.norm()
                    else:
                        delta = -n_steps * state["lr"] * torch.sign(vec)
                    offset = 0
                    with torch.no_grad():
                        for p, p0 in zip(params, theta0):
                            p.copy_(p0 + delta[offset : offset + p.numel()].reshape(p.shape).to(p.dtype))
                            offset += p.numel()
                    changes[name] = _heldout(module, batch, G, args.chunk)
                with torch.no_grad():
                    for p, p0 in zip(params, theta0):
                        p.copy_(p0)
                keys = ("T", "logT", "R", "sum")
                was = torch.isfinite(before["T"])
                readable = {k: torch.isfinite(v["T"]) & was for k, v in changes.items()}
                delta = {k: {key: v[key] - before[key] for key in keys} for k, v in changes.items()}
                row = {"kind": kind, "adam_steps": n_steps}
                for name in changes:
                    row[name] = paired(delta[name], readable[name])
                    row[name]["readable_after"] = float(torch.isfinite(changes[name]["T"]).double().mean())
                nulls = [k for k in changes if k.startswith("null")]
                if nulls:  # GRPO minus the nulls' mean, paired per context and rollout
                    ok = torch.stack([readable[k] for k in changes]).all(0)
                    diff = {
                        key: delta["grpo"][key] - torch.stack([delta[k][key] for k in nulls]).mean(0)
                        for key in keys
                    }
                    row["grpo_minus_null"] = {**paired(diff, ok), "readable_after": float(ok.double().mean())}
                rows.append(row)
                _print_row(Path(run).name, row)
        report["runs"][Path(run).name] = {
            "config": state["config"],
            "batches": state["batches"],
            "rollouts": state["batches"] * 4 * state["meta"]["group_size"],
            "trained_parameters": P,
            "half_cosine": {k: v["half_cosine"] for k, v in dirs.items()},
            "estimate_seconds_per_batch": sorted(state["seconds"])[len(state["seconds"]) // 2],
            "before": {k: float(v[torch.isfinite(v)].mean()) for k, v in before.items()},
            "rows": rows,
            "check_seconds": time.perf_counter() - t0,
        }
        cos = ", ".join(f"{k} {v['half_cosine']:+.3f}" for k, v in dirs.items())
        print(f"{Path(run).name}: {state['batches']} batches, P = {P}, half cosine {cos}", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1))
    return report


def _fmt(c: dict) -> str:
    return f"{c['mean']:+.3f} [{c['lo']:+.3f}, {c['hi']:+.3f}]"


def _print_row(run: str, row: dict) -> None:
    for name in [k for k in row if k not in ("kind", "adam_steps")]:
        r = row[name]
        print(
            f"| {run} | {row['kind']} x{row['adam_steps']} | {name} | dT {_fmt(r['T'])} "
            f"| dlogT {_fmt(r['logT'])} | dR {_fmt(r['R'])} "
            f"| dsum {_fmt(r['sum'])} | readable {r['readable_after']:.2f} |",
            flush=True,
        )


def main(argv: list[str] | None = None) -> dict | None:
    from grpo_signal import add_train_contexts_argument

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    est = sub.add_parser("estimate", help="accumulate the GRPO and null directions over training batches")
    est.add_argument("--out", required=True, help="run folder (state.pt; a rerun continues it)")
    est.add_argument("--batches", type=int, default=32)
    est.add_argument("--sde-steps", type=int, default=None, help="SDE noise at the first k steps only")
    est.add_argument("--eta", type=float, default=None)
    est.add_argument("--group-size", type=int, default=None)
    est.add_argument("--advantage", default="eq9 (today)", help="an advantage lever of grpo_snr.py")
    est.add_argument("--params", default="all parameters", help="a parameter lever of grpo_snr.py")
    est.add_argument("--nulls", type=int, default=2, help="random-advantage directions on the same rollouts")
    est.add_argument("--world-model", default="sft_default")
    add_train_contexts_argument(est)
    est.add_argument("--threads", type=int, default=2)
    chk = sub.add_parser("check", help="step along each direction; paired held-out T before and after")
    chk.add_argument("runs", nargs="+")
    chk.add_argument("--regime", default="counterfactual", help="held-out regime (its val split)")
    chk.add_argument("--contexts", type=int, default=16)
    chk.add_argument("--rollouts", type=int, default=4, help="rollouts per held-out context")
    chk.add_argument("--sizes", type=float, nargs="+", default=[10.0, 40.0], help="lengths, Adam steps")
    chk.add_argument("--kind", nargs="+", default=["grad"], choices=["grad", "sign"])
    chk.add_argument("--chunk", type=int, default=4, help="contexts per sampling call")
    chk.add_argument("--json", type=Path, default=None)
    chk.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    return {"estimate": cmd_estimate, "check": cmd_check}[args.command](args)


if __name__ == "__main__":
    main()
