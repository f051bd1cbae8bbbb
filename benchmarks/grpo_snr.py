"""Per-rollout squared signal-to-noise ``r2`` of the GRPO update direction, with a 95 % interval.

What is measured. A batch ``b`` (one iteration: the 4 training contexts of ``configs/grpo.yaml`` x G
rollouts, fresh noise) gives the update direction ``x_b = -1/(N S) sum_i A_i sum_k grad log p_k,i`` over
its ``N`` rollouts and the ``S`` trained steps, at the shipped SFT weights (where the ratio is 1, the clip
and the KL's gradient are 0, so this is exactly the gradient of eq. 11 + beta KL; the gradient-norm clip
only rescales it). Batches are independent and identically distributed, with mean ``mu`` (the expected
update) and covariance ``C``. The per-rollout ``r2`` is the one that makes a batch of ``N`` rollouts have
signal-to-noise ``N r2``:

    r2 = ||mu||^2 / (N tr C)

so a run's summed update over ``M`` rollouts in all has signal-to-noise ``M r2`` (issue 28; grpo.md 6b).

Two estimators from ``K`` batches, both functions of the Gram matrix ``X X^T`` of the batch vectors:

- pairwise: ``||mu||^2`` by the unbiased U-statistic ``sum_{a != b} x_a . x_b / (K (K - 1))``, ``tr C`` by the
  unbiased ``sum_a ||x_a - x_bar||^2 / (K - 1)``, ``r2 = U / (N V)``;
- split-half: the cosine ``c`` of the means of two random halves (``m = N K / 2`` rollouts each) has
  ``c ~ m r2 / (1 + m r2)`` when the noise spreads over many directions, so ``r2 = c / ((1 - c) m)``, ``c``
  averaged over many random splits (the form of grpo.md 6b).

The interval is the leave-one-batch-out jackknife's, ``estimate +- t_{K-1} se``. A ratio of two variants
measured on the same batches (the advantage and parameter levers) has its own paired jackknife interval.

Gradients are recorded per rollout and per trained step as a count sketch per parameter group (each
coordinate hashed, with a random sign, into one of ``--sketch`` buckets; inner products are preserved in
expectation), plus the exact gradient of LoRA's ``B`` at initialisation (``B = 0``: ``grad_B = grad_W A^T``).
The levers that only change the advantage or the trained parameters are then computed afterwards from the
same rollouts; the exact full gradient of today's advantage is stored too, to check the sketch.

    python benchmarks/grpo_snr.py record --out runs/snr/base --batches 24            # today's config
    python benchmarks/grpo_snr.py record --out runs/snr/sde3 --sde-steps 3            # SDE at 0-2 only
    python benchmarks/grpo_snr.py analyse runs/snr/base runs/snr/sde3 --json benchmarks/results/grpo_snr.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

T_975 = {  # two-sided 95 % quantiles of Student's t by degrees of freedom (scipy.stats.t.ppf(0.975, df))
    1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
    11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093,
    20: 2.086, 22: 2.074, 24: 2.064, 26: 2.056, 28: 2.048, 30: 2.042, 40: 2.021, 60: 2.000, 120: 1.980,
}  # fmt: skip


def t_quantile(df: int) -> float:
    """Student's t 0.975 quantile for ``df`` degrees of freedom (the next tabulated df below, so never
    narrower than the exact one); 1.96 above 120."""
    if df < 1:
        raise ValueError(f"the interval needs at least 2 batches (df >= 1), got df = {df}")
    return T_975[max(d for d in T_975 if d <= df)] if df <= 120 else 1.96


# ---------------------------------------------------------------------------------------------- estimators


def pairwise_parts(gram: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unbiased ``(||mu||^2, tr C)`` from the Gram matrix ``(K, K)`` of ``K`` iid vectors."""
    K = gram.shape[0]
    if gram.shape != (K, K) or K < 2:
        raise ValueError(f"gram must be (K, K) with K >= 2, got {tuple(gram.shape)}")
    total, diag = gram.sum(), gram.diagonal().sum()
    signal = (total - diag) / (K * (K - 1))  # mean of x_a . x_b over a != b
    noise = (diag - total / K) / (K - 1)  # sum_a ||x_a - x_bar||^2 / (K - 1)
    return signal, noise


def pairwise_r2(gram: torch.Tensor, n: int) -> float:
    """``r2 = ||mu||^2 / (n tr C)`` by the pairwise estimator, ``n`` rollouts per vector."""
    signal, noise = pairwise_parts(gram)
    return float(signal / (n * noise))


def pairwise_interval(gram: torch.Tensor, n: int) -> dict[str, float]:
    """Pairwise ``r2`` with its standard error from the U-statistic's own variance (Hoeffding):
    ``Var U = 4 (K - 2) zeta_1 / (K (K - 1)) + 2 zeta_2 / (K (K - 1))`` with ``zeta_1 = Var(mu . x)`` and
    ``zeta_2 = Var(x_a . x_b)``, each estimated without bias (``||mu||^4`` by the mean product over four
    distinct batches); ``tr C`` is
    treated as known (it concentrates over many directions). The jackknife of a U-statistic whose signal
    is near 0 overstates the variance about twofold, so this is the pairwise estimator's interval (t
    quantile with ``K - 1`` degrees of freedom). Where the noise spreads over few directions (``d_eff`` of
    tens) ``U`` and ``tr C`` move together and the interval is conservative."""
    K = gram.shape[0]
    if K < 3:
        raise ValueError(f"the pairwise interval needs at least 3 batches, got {K}")
    signal, noise = pairwise_parts(gram)
    h = gram - torch.diag(gram.diagonal())  # (K, K) off-diagonal x_a . x_b
    sq = (h**2).sum()
    pair_sq = sq / (K * (K - 1))  # E[(x_a . x_b)^2]
    row = h.sum(1)  # (K,)
    t3 = (row**2).sum() - sq  # sum over ordered distinct triples of (x_a . x_b)(x_a . x_c)
    triple = t3 / (K * (K - 1) * (K - 2))  # E[(x_a . x_b)(x_a . x_c)] = zeta_1 + ||mu||^4
    # ||mu||^4 without bias: the mean of (x_a . x_b)(x_c . x_d) over distinct a, b, c, d (0 below 4 batches)
    s4 = h.sum() ** 2 - 4 * t3 - 2 * sq
    mu4 = s4 / (K * (K - 1) * (K - 2) * (K - 3)) if K >= 4 else signal**2
    zeta1 = (triple - mu4).clamp_min(0)
    zeta2 = (pair_sq - mu4).clamp_min(0)
    var_u = (4 * (K - 2) * zeta1 + 2 * zeta2) / (K * (K - 1))
    est, se, q = float(signal / (n * noise)), float(var_u.sqrt() / (n * noise)), t_quantile(K - 1)
    return {"estimate": est, "se": se, "lo": est - q * se, "hi": est + q * se}


def _splits(K: int, count: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.stack([torch.randperm(K, generator=g) for _ in range(count)])  # (count, K)


def split_half_r2(gram: torch.Tensor, n: int, splits: int = 200, seed: int = 0) -> float:
    """``r2`` from the mean cosine ``c`` of the means of two random halves: ``c / ((1 - c) m)``, ``m`` the
    rollouts in a half (``n K / 2``, the odd batch left out)."""
    K = gram.shape[0]
    h = K // 2
    if h < 1:
        raise ValueError(f"split halves need at least 2 batches, got {K}")
    cos = []
    for perm in _splits(K, splits, seed):
        a, b = perm[:h], perm[h : 2 * h]
        ab = gram[a][:, b].sum()
        aa, bb = gram[a][:, a].sum(), gram[b][:, b].sum()
        cos.append(ab / (aa * bb).clamp_min(1e-300).sqrt())
    c = float(torch.stack(cos).mean())
    return c / ((1 - c) * n * h)


def jackknife(estimator: Callable[[torch.Tensor], float], grams: list[torch.Tensor]) -> tuple[float, float]:
    """``(estimate, standard error)`` of ``estimator(*grams)`` by leave-one-batch-out (the same batch out of
    every Gram matrix, so paired variants stay paired)."""
    K = grams[0].shape[0]
    full = estimator(*grams)
    keep = [torch.cat([torch.arange(i), torch.arange(i + 1, K)]) for i in range(K)]
    loo = torch.tensor([estimator(*(g[k][:, k] for g in grams)) for k in keep], dtype=torch.float64)
    se = math.sqrt((K - 1) / K * float(((loo - loo.mean()) ** 2).sum()))
    return full, se


def interval(estimator, grams: list[torch.Tensor]) -> dict[str, float]:
    """Estimate, jackknife standard error and 95 % t interval of ``estimator(*grams)``."""
    est, se = jackknife(estimator, grams)
    q = t_quantile(grams[0].shape[0] - 1)
    return {"estimate": est, "se": se, "lo": est - q * se, "hi": est + q * se}


def effective_dimension(gram: torch.Tensor) -> float:
    """``(tr C)^2 / tr C^2`` of the noise, from the centred Gram matrix (the number of directions the noise
    spreads over; the pairwise estimator's standard error is about ``sqrt(2 / d_eff) / (K n)``).

    ``tr C^2 = E[(e_a . e_b)^2]`` for independent noise vectors, estimated by the centred off-diagonal
    Gram entries (the centring's ``1/K`` correlations are ignored)."""
    K = gram.shape[0]
    H = torch.eye(K, dtype=gram.dtype) - 1.0 / K
    cg = H @ gram @ H * (K / (K - 1))  # (K, K) centred, unbiased on the diagonal
    off = cg[~torch.eye(K, dtype=torch.bool)]
    trace = cg.diagonal().mean()
    return float(trace**2 / (off**2).mean())


# ---------------------------------------------------------------------------------------------- recording


def parameter_group(name: str) -> str:
    """The lever group of an ``ActionDiT`` parameter (the trained-parameter levers are unions of these).
    ``action`` is the pathway of the commanded motion: the action embedder and, in a model with
    ``camera_rays``, the projection of the commanded pose's rays."""
    rules = [
        (r"(action_embedder|ray_embed)\.", "action"),
        (r"blocks\.\d+\.adaLN_modulation\.", "adaln"),
        (r"blocks\.\d+\.attns\.", "attn"),
        (r"blocks\.\d+\.mlp\.", "mlp"),
        (r"(patch_embed|t_embedder)\.", "embed"),
        (r"final_layer\.", "final"),
    ]
    for pattern, group in rules:
        if re.match(pattern, name):
            return group
    raise ValueError(f"parameter {name!r} is in no lever group; add a rule to parameter_group")


LORA_TARGETS = r"blocks\.\d+\.(attns\.\d+\.(qkv|proj)|mlp\.(0|2))\.weight"  # rlwg.training.lora's default


class GradientSketch:
    """Count sketch of a gradient per parameter group, and LoRA ``grad_B`` at ``B = 0`` for rank ``r``.

    ``buckets`` per group (fewer if the group is smaller: then the group is kept exactly). The hash and
    signs are fixed by ``seed``, so every batch is sketched the same way."""

    def __init__(
        self, named_params: list[tuple[str, torch.nn.Parameter]], buckets: int, rank: int, seed: int
    ):
        g = torch.Generator().manual_seed(seed)
        self.names = [n for n, _ in named_params]
        self.groups = sorted({parameter_group(n) for n in self.names})
        size = {
            grp: sum(p.numel() for n, p in named_params if parameter_group(n) == grp) for grp in self.groups
        }
        self.width = {grp: min(buckets, size[grp]) for grp in self.groups}
        self.hash, self.lora_a = [], {}
        offset = dict.fromkeys(self.groups, 0)
        for name, p in named_params:
            grp = parameter_group(name)
            if self.width[grp] == size[grp]:  # exact: coordinates laid out in order, sign +1
                idx = torch.arange(offset[grp], offset[grp] + p.numel())
                sign = torch.ones(p.numel())
                offset[grp] += p.numel()
            else:
                idx = torch.randint(0, self.width[grp], (p.numel(),), generator=g)
                sign = torch.randint(0, 2, (p.numel(),), generator=g).float() * 2 - 1
            self.hash.append((grp, idx, sign))
            if re.fullmatch(LORA_TARGETS, name):
                fan_in = p.shape[1]  # peft's kaiming_uniform(a = sqrt 5) of A: U(-1/sqrt(in), 1/sqrt(in))
                self.lora_a[name] = (torch.rand(rank, fan_in, generator=g) * 2 - 1) / math.sqrt(fan_in)

    def to(self, device) -> GradientSketch:
        self.hash = [(grp, idx.to(device), sign.to(device)) for grp, idx, sign in self.hash]
        self.lora_a = {name: a.to(device) for name, a in self.lora_a.items()}
        return self

    def __call__(self, grads: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        device = grads[0].device
        out = {grp: torch.zeros(self.width[grp], device=device) for grp in self.groups}
        lora = []
        for name, gr, (grp, idx, sign) in zip(self.names, grads, self.hash):
            gr = gr.detach().float()
            out[grp].index_add_(0, idx, gr.flatten() * sign)
            if name in self.lora_a:
                lora.append((gr @ self.lora_a[name].T).flatten())  # (out * r,) grad of B
        out["lora"] = torch.cat(lora)
        return {grp: v.cpu() for grp, v in out.items()}


def _log_prob_grads(module, traj, rows_steps, params) -> list[list[torch.Tensor]]:
    from rlwg.diffusion import recompute_transition, transition_log_prob

    out = []
    for i, k in rows_steps:
        rows = torch.tensor([i], device=traj.states.device)
        mean, std = recompute_transition(module.world_model, traj, k, rows)
        lp = transition_log_prob(traj.states[k + 1, rows], mean, std)  # (1,)
        grads = torch.autograd.grad(lp.sum(), params, allow_unused=True)
        out.append([torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)])
    return out


def _per_batch_record(module, meta, traj, scores, finite_video, steps, params, sketch) -> dict:
    """The batch's update direction for each advantage lever, sketched (one batched forward per trained
    step and a backward per lever): no per-rollout gradients, so levers must be named before recording."""
    from rlwg.diffusion import recompute_transition, transition_log_prob

    scores = {k: v.detach().double().cpu() for k, v in scores.items()}
    advs = _advantages(meta, {"scores": scores, "finite_video": finite_video.cpu()})
    if meta.get("advantages"):  # --advantages: only the named levers (each costs a backward per step)
        advs = {name: advs[name] for name in meta["advantages"]}
    N, S = traj.video.shape[0], len(steps)
    weights = {
        name: (A * trained).float().to(traj.states.device) / (N * S) for name, (A, trained) in advs.items()
    }
    acc = {name: [torch.zeros_like(p) for p in params] for name in advs}
    rows = torch.arange(N, device=traj.states.device)
    for k in steps:
        mean, std = recompute_transition(module.world_model, traj, k, rows)
        lp = transition_log_prob(traj.states[k + 1], mean, std)  # (N,)
        lp = torch.where(finite_video.to(lp.device), lp, torch.zeros_like(lp))
        for j, (name, w) in enumerate(weights.items()):
            grads = torch.autograd.grad(
                -(w * lp).sum(), params, retain_graph=j < len(weights) - 1, allow_unused=True
            )
            for a, g in zip(acc[name], grads):
                if g is not None:
                    a += g
    return {
        "scores": scores,
        "finite_video": finite_video.cpu(),
        "sketch_batch": {name: sketch(grads) for name, grads in acc.items()},
    }


def probe_module(world_model: str, sde_steps=None, eta=None, group_size=None):
    """``configs/grpo.yaml``'s module (``grpo_signal.build``) with a probe's sampler and group size, no KL
    reference (its gradient is 0 at the reference), the policy in eval mode as GRPO runs it."""
    from grpo_signal import build

    sampler = {"noise_period": None, "batch_size": 1}  # 4 rollouts per forward: faster on the CPU
    if sde_steps is not None:
        sampler["sde_steps"] = sde_steps
    if eta is not None:
        sampler["eta"] = eta
    groups = {"sampler": sampler, "update": {"kl_beta": 0.0}}
    if group_size is not None:
        groups["group_size"] = group_size
    module = build(world_model, **groups)
    module.world_model.eval()
    return module


def cmd_record(args) -> None:
    """Sample batches, score them, and save each rollout's sketched per-step gradient of ``log p``."""
    from grpo_signal import batch_contexts, training_pool

    from rlwg.rewards.advantage import group_advantages
    from rlwg.training.grpo_loss import trained_steps

    if args.advantages and not args.per_batch:
        raise SystemExit("--advantages names the levers of a --per-batch record; add --per-batch")
    unknown = [name for name in args.advantages or [] if name not in ADVANTAGE_LEVERS]
    if unknown:
        raise SystemExit(f"--advantages: unknown lever(s) {unknown}; choose from {list(ADVANTAGE_LEVERS)}")
    torch.set_num_threads(args.threads)
    module = probe_module(args.world_model, args.sde_steps, args.eta, args.group_size).to(args.device)
    G, o = module.hparams.group_size, module.options
    S = o.sampler.num_steps
    steps = trained_steps(S, o.update.timestep_fraction, 1)[0].tolist()
    named = [(n, p) for n, p in module.world_model.named_parameters() if p.requires_grad]
    params = [p for _, p in named]
    sketch = GradientSketch(named, args.sketch, args.lora_rank, seed=1234).to(args.device)
    pool = training_pool(args.train_contexts)
    pool = {k: v.to(args.device) if torch.is_tensor(v) else v for k, v in pool.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "per_batch": args.per_batch,
        "advantages": args.advantages,
        "group_size": G,
        "num_steps": S,
        "trained_steps": steps,
        "sde_steps": o.sampler.sde_steps,
        "eta": o.sampler.eta,
        "unreadable_weight": o.advantage.unreadable_weight,
        "clip_max": o.advantage.clip_max,
        "weights": dict(module.rewards.weights),
        "sketch": args.sketch,
        "lora_rank": args.lora_rank,
        "world_model": args.world_model,
        "threads": args.threads,
        "host": torch.cuda.get_device_name() if args.device == "cuda" else platform.machine(),
        "device": args.device,
        "train_contexts": args.train_contexts,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    for b in range(args.start, args.start + args.batches):
        path = out / f"batch_{b:04d}.pt"
        if path.exists():
            continue
        t0 = time.perf_counter()
        train = batch_contexts(pool, b)  # the config's 4 every batch, or the next 4 of --train-contexts
        traj = module.sample(train, G, module.context_seeds(train, args.stream, b))
        t_sample = time.perf_counter() - t0
        scores = module.rewards(traj, train, module.evaluate(traj.video))  # name -> (N,)
        N = traj.video.shape[0]
        finite_video = torch.isfinite(traj.video).flatten(1).all(1)  # (N,)
        today, _ = group_advantages(
            scores, G, module.rewards.weights, unreadable_weight=o.advantage.unreadable_weight
        )
        valid = torch.stack([torch.isfinite(r) for r in scores.values()], -1).all(-1)
        trained = (valid | finite_video) if o.advantage.unreadable_weight > 0 else valid
        clip = o.advantage.clip_max or math.inf
        a_today = today.double().clamp(-clip, clip) * trained
        t1 = time.perf_counter()
        if args.per_batch:
            record = _per_batch_record(module, meta, traj, scores, finite_video, steps, params, sketch)
            record["seconds"] = {"sample": t_sample, "total": time.perf_counter() - t0}
            torch.save(record, path)
            print(f"batch {b}: {record['seconds']['total']:.1f} s", flush=True)
            continue
        exact = [torch.zeros_like(p, dtype=torch.float64) for p in params]
        sketches: dict[str, list] = {}
        for i in range(N):
            if not finite_video[i]:
                per_step = [[torch.zeros_like(p) for p in params] for _ in steps]
            else:
                per_step = _log_prob_grads(module, traj, [(i, k) for k in steps], params)
            for grads in per_step:
                for e, gr in zip(exact, grads):
                    e -= a_today[i] / (N * len(steps)) * gr.double()
                for grp, v in sketch(grads).items():
                    sketches.setdefault(grp, []).append(v)
        record = {
            "scores": {k: v.detach().double().cpu() for k, v in scores.items()},
            "finite_video": finite_video.cpu(),
            "sketch": {grp: torch.stack(v).reshape(N, len(steps), -1) for grp, v in sketches.items()},
            "exact_today": torch.cat([e.flatten() for e in exact]).float().cpu(),
            "seconds": {
                "sample": t_sample,
                "total": time.perf_counter() - t0,
                "grads": time.perf_counter() - t1,
            },
        }
        torch.save(record, path)
        T = -record["scores"]["trans"]
        print(
            f"batch {b}: {record['seconds']['total']:.0f} s (sample {t_sample:.0f}, grads "
            f"{record['seconds']['grads']:.0f}); T mean {T[torch.isfinite(T)].mean():.2f}, "
            f"unreadable {int((~valid).sum())}/{N}",
            flush=True,
        )


# ---------------------------------------------------------------------------------------------- analysis


def load_run(path: Path) -> tuple[dict, list[dict]]:
    meta = json.loads((path / "meta.json").read_text())
    batches = [torch.load(p, weights_only=False) for p in sorted(path.glob("batch_*.pt"))]
    if len(batches) < 4:
        raise ValueError(f"{path}: {len(batches)} recorded batches; the interval needs at least 4")
    return meta, batches


def _advantages(meta: dict, record: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """The advantage levers of one batch: name -> (A (N,), trained (N,)), |A| bounded as the config's."""
    from rlwg.rewards.advantage import group_advantages, leave_one_out_advantages

    G, sc = meta["group_size"], record["scores"]
    valid = torch.stack([torch.isfinite(v) for v in sc.values()], -1).all(-1)  # (N,)
    finite = record["finite_video"]
    clip = meta["clip_max"] or math.inf
    w = meta["weights"]

    def eq9(rewards, uw):
        a, _ = group_advantages(rewards, G, {k: w.get(k, 1.0) for k in rewards}, unreadable_weight=uw)
        return a.double().clamp(-clip, clip), (valid | finite) if uw > 0 else valid

    out = {
        "eq9 (today)": eq9(sc, meta["unreadable_weight"]),
        "eq9, unreadable_weight 0": eq9(sc, 0.0),
        "eq9, T + R only": eq9({k: sc[k] for k in ("trans", "rot")}, meta["unreadable_weight"]),
        "eq9, T only": eq9({"trans": sc["trans"]}, meta["unreadable_weight"]),
        "leave-one-out, batch floor": (leave_one_out_advantages(sc, G, w).double(), finite),
        "leave-one-out, T only": (leave_one_out_advantages({"trans": sc["trans"]}, G).double(), finite),
    }
    assert tuple(out) == ADVANTAGE_LEVERS
    return out


ADVANTAGE_LEVERS = (  # the names of _advantages' levers, in its order
    "eq9 (today)",
    "eq9, unreadable_weight 0",
    "eq9, T + R only",
    "eq9, T only",
    "leave-one-out, batch floor",
    "leave-one-out, T only",
)

PARAMETER_LEVERS = {
    "all parameters": ["action", "adaln", "attn", "embed", "final", "mlp"],
    "action pathway + adaLN": ["action", "adaln"],
    "adaLN only": ["adaln"],
    "action embedder only": ["action"],
    "attention + MLP": ["attn", "mlp"],
    "LoRA r4 (B at init)": ["lora"],
    "LoRA r4 + action + adaLN": ["lora", "action", "adaln"],
}


COMBINATIONS = [("leave-one-out, batch floor", "action pathway + adaLN")]  # advantage x parameter levers


def batch_vectors(
    meta: dict, batches: list[dict], advantage: str, groups: list[str], steps=None
) -> torch.Tensor:
    """``(K, D)`` float64: each batch's update direction ``-1/(N S) sum_i A_i sum_k s_ik`` (sketched)."""
    out = []
    for rec in batches:
        if "sketch_batch" in rec:  # recorded per batch (--per-batch): the lever's own sketched direction
            if steps is not None:
                raise ValueError("a --per-batch run holds the sum over the trained steps only")
            out.append(torch.cat([rec["sketch_batch"][advantage][g].double() for g in groups]))
            continue
        A, trained = _advantages(meta, rec)[advantage]
        A = A * trained  # (N,)
        sk = torch.cat([rec["sketch"][g].double() for g in groups], -1)  # (N, S, D)
        if steps is not None:
            sk = sk[:, steps]
        N, S = sk.shape[:2]
        out.append(-(A[:, None, None] * sk).sum((0, 1)) / (N * S))  # (D,)
    return torch.stack(out)


def _row(name: str, run: str, grams: list[torch.Tensor], n: int, base=None) -> dict:
    g = grams[0]
    row = {
        "lever": name,
        "run": run,
        "batches": g.shape[0],
        "rollouts_per_batch": n,
        "pairwise": pairwise_interval(g, n),
        "split_half": interval(lambda x: split_half_r2(x, n, splits=100), [g]),
        "d_eff": effective_dimension(g),
    }
    if base is not None:  # paired ratio to the base lever on the same batches
        row["ratio_to_today"] = interval(lambda x, y: pairwise_r2(x, n) / pairwise_r2(y, n), [g, base])
    return row


def truth_share(meta: dict, batches: list[dict], draws: int = 8) -> dict:
    """The evaluator's own share of the within-group variance of T: its T on the true renders of the
    training contexts under pixel noise 0.02 (``grpo_signal.py truth``), against the rollouts' spread."""
    from types import SimpleNamespace

    from grpo_signal import build, contexts

    module, train = build(meta["world_model"]), contexts()
    g = torch.Generator().manual_seed(0)
    T = []
    for _ in range(draws):
        noise = 0.02 * torch.randn(train["frames"].shape, generator=g)
        video = (train["frames"] + noise).clamp(0, 1)
        s = module.metric_rewards(SimpleNamespace(video=video, group_size=1), train, module.evaluate(video))
        T.append(-s["trans"])
    T = torch.stack(T).double()  # (draws, contexts)
    G, within = meta["group_size"], []
    for rec in batches:
        t = (-rec["scores"]["trans"]).reshape(-1, G)  # (groups, G)
        for row in t:
            row = row[torch.isfinite(row)]
            if row.numel() > 1:
                within.append(float(row.var(correction=0)))
    var_within = sum(within) / len(within)
    return {
        "truth_T_mean": float(T.mean()),
        "truth_T_sd_within_context": float(T.std(0).mean()),
        "truth_T_mean_square": float((T**2).mean()),
        "rollout_T_within_group_var": var_within,
        "share_upper_bound": float((T**2).mean()) / var_within,
    }


def cmd_analyse(args) -> None:
    torch.set_num_threads(1)
    rows, extra = [], {}
    base_name, all_groups = "eq9 (today)", PARAMETER_LEVERS["all parameters"]
    for path in args.runs:
        meta, batches = load_run(path)
        run, n = path.name, meta["group_size"] * 4
        gram = lambda X: X @ X.T
        base = gram(batch_vectors(meta, batches, base_name, all_groups))
        per_batch = "sketch_batch" in batches[0]
        if not per_batch:
            exact = torch.stack([b["exact_today"].double() for b in batches])
            rows.append(_row("eq9 (today), exact full gradient", run, [gram(exact)], n))
        levers = list(batches[0]["sketch_batch"]) if per_batch else list(_advantages(meta, batches[0]))
        for adv in levers:
            rows.append(_row(adv, run, [gram(batch_vectors(meta, batches, adv, all_groups))], n, base))
        for adv, lever in COMBINATIONS:
            if adv in levers:
                g = gram(batch_vectors(meta, batches, adv, PARAMETER_LEVERS[lever]))
                rows.append(_row(f"{adv}, {lever}", run, [g], n, base))
        for lever, groups in PARAMETER_LEVERS.items():
            if lever != "all parameters":
                g = gram(batch_vectors(meta, batches, base_name, groups))
                rows.append(_row(f"{base_name}, {lever}", run, [g], n, base))
        for k in range(0 if per_batch else len(meta["trained_steps"])):
            g = gram(batch_vectors(meta, batches, base_name, all_groups, steps=[k]))
            rows.append(_row(f"{base_name}, step {meta['trained_steps'][k]} alone", run, [g], n))
        sec = [b["seconds"]["total"] for b in batches]
        extra[run] = {"meta": meta, "seconds_per_batch": sum(sec) / len(sec), "seconds_total": sum(sec)}
        if args.truth and run == args.runs[0].name:
            extra["truth"] = truth_share(meta, batches)
    f = lambda d: f"{d['estimate']:.2e} [{d['lo']:.1e}, {d['hi']:.1e}]"
    print(
        "| run | lever | K x N | r2 pairwise [95 %] | r2 split-half [95 %] | ratio to today [95 %] | d_eff |"
    )
    print("|---|---|---|---|---|---|---:|")
    for r in rows:
        ratio = r.get("ratio_to_today")
        ratio = f"{ratio['estimate']:.2f} [{ratio['lo']:.2f}, {ratio['hi']:.2f}]" if ratio else "-"
        size = f"{r['batches']} x {r['rollouts_per_batch']}"
        print(
            f"| {r['run']} | {r['lever']} | {size} | {f(r['pairwise'])} | "
            f"{f(r['split_half'])} | {ratio} | {r['d_eff']:.0f} |"
        )
    print(json.dumps(extra, indent=1))
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "runs": extra}, indent=1))


def pool(parts: list[dict]) -> dict[str, float]:
    """Inverse-variance pooling of estimates ``{"estimate", "se"}`` from independent batch sets of one
    configuration (a 95 % normal interval)."""
    w = [1.0 / p["se"] ** 2 for p in parts]
    est = sum(wi * p["estimate"] for wi, p in zip(w, parts)) / sum(w)
    se = 1.0 / math.sqrt(sum(w))
    return {"estimate": est, "se": se, "lo": est - 1.96 * se, "hi": est + 1.96 * se}


def _config_key(meta: dict) -> tuple:
    return (meta["group_size"], meta["sde_steps"], meta["eta"], tuple(meta["trained_steps"]))


def cmd_pool(args) -> None:
    """Pool the pairwise r2 of each (configuration, lever) over ``analyse`` JSON files of independent
    batches (different ``--start`` ranges; CPU and GPU batches alike)."""
    groups: dict[tuple, list] = {}
    for path in args.json_files:
        data = json.loads(path.read_text())
        for row in data["rows"]:
            key = (_config_key(data["runs"][row["run"]]["meta"]), row["lever"])
            groups.setdefault(key, []).append(row)
    out = []
    for (config, lever), rows in groups.items():
        pooled = pool([r["pairwise"] for r in rows])
        runs = "+".join(r["run"] for r in rows)
        size = sum(r["batches"] * r["rollouts_per_batch"] for r in rows)
        out.append({"config": config, "lever": lever, "runs": runs, "rollouts": size, "pairwise": pooled})
        ci = f"{pooled['estimate']:.2e} [{pooled['lo']:.1e}, {pooled['hi']:.1e}]"
        print(f"| {runs} | {lever} | {size} | {ci} |")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))


def main() -> None:
    from grpo_signal import add_train_contexts_argument

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="sample batches and save their sketched per-rollout gradients")
    rec.add_argument(
        "--out", required=True, help="folder of batch_NNNN.pt files (a rerun adds the missing ones)"
    )
    rec.add_argument("--batches", type=int, default=24)
    rec.add_argument(
        "--start", type=int, default=0, help="first batch index (the noise of (seed, stream, b))"
    )
    rec.add_argument("--stream", type=int, default=11, help="noise stream of the batches (training draws 0)")
    rec.add_argument("--sde-steps", type=int, default=None, help="SDE noise at the first k steps only")
    rec.add_argument("--eta", type=float, default=None)
    rec.add_argument("--group-size", type=int, default=None)
    rec.add_argument("--sketch", type=int, default=8192, help="count-sketch buckets per parameter group")
    rec.add_argument("--lora-rank", type=int, default=4)
    rec.add_argument("--world-model", default="sft_default")
    add_train_contexts_argument(rec)
    rec.add_argument("--threads", type=int, default=1)
    rec.add_argument("--device", default="cpu")
    rec.add_argument(
        "--advantages",
        nargs="+",
        default=None,
        help="with --per-batch: only these advantage levers (eq9 (today) among them for the ratios)",
    )
    rec.add_argument(
        "--per-batch",
        action="store_true",
        help="sketch each advantage lever's batch direction, not each rollout",
    )
    ana = sub.add_parser("analyse", help="r2 with intervals per lever from recorded runs")
    ana.add_argument("runs", nargs="+", type=Path)
    ana.add_argument("--json", type=Path, default=None)
    ana.add_argument("--truth", action="store_true", help="also the evaluator's share of the T spread")
    po = sub.add_parser("pool", help="pool analyse JSONs of independent batches of the same configurations")
    po.add_argument("json_files", nargs="+", type=Path)
    po.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    {"record": cmd_record, "analyse": cmd_analyse, "pool": cmd_pool}[args.command](args)


if __name__ == "__main__":
    main()
