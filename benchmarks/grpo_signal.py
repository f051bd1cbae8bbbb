"""Probes of the embedded GRPO run's learning signal (benchmarks/results/grpo.md, "Session 5").

A ``GRPOModule`` built as ``configs/grpo.yaml`` builds it (G = 4, 10 SDE steps at eta 1, the first 3
trained, lr 2.5e-5, ``unreadable_weight`` 2, the 4 training contexts), driven without a Trainer:

    python benchmarks/grpo_signal.py sign --sign 1 --iters 4   # GRPO, then a paired evaluation
    python benchmarks/grpo_signal.py sign --sign -1 --iters 4  # the same with negated advantages
    python benchmarks/grpo_signal.py sign --sign 0 --iters 4   # null: random z-scored advantages
    python benchmarks/grpo_signal.py window                    # T spread, SDE noise at some steps only
    python benchmarks/grpo_signal.py table-noise               # the held-out table's T over noise streams
    python benchmarks/grpo_signal.py truth                     # the evaluator on the true renders

``--world-model`` takes a shipped name or an exported ``.safetensors`` (e.g. the session-3 SFT model:
``git show e98c5b6~1:rlwg/weights/sft_default.safetensors > /tmp/s3.safetensors``, its ``.json`` beside
it). ``sign``'s paired evaluation is the 4 training contexts x 8 rollouts on noise stream 7 (never drawn
in training) and the held-out counterfactual table (4 sequences x 2 rollouts, stream 3, as
``BeforeAfterTable``). The gradient's signal-to-noise across batches (grpo.md 6b's ``gradcos``) is
``benchmarks/grpo_snr.py``, with intervals. Each command takes 2-7 minutes on one or two CPU threads
(``--threads``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from types import SimpleNamespace

import torch
import yaml
from torch.utils.data import default_collate

from rlwg.data.synthetic import SyntheticDataModule
from rlwg.diffusion import predict
from rlwg.diffusion.rollout import Trajectory, _generators
from rlwg.diffusion.schedule import timesteps
from rlwg.diffusion.sde import ode_step, sde_step
from rlwg.evaluators.proxy_video import ProxyVideoQuality
from rlwg.rewards.advantage import group_advantages
from rlwg.training.grpo import GRPOModule

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "grpo.yaml"


def build(world_model: str, **groups: dict) -> GRPOModule:
    """The module of ``configs/grpo.yaml`` (read from the file, so the probes follow the config), with its
    AdamW (``module.opt``) for use outside a Trainer (the iterations pass ``backward``); ``world_model``
    replaces the config's, and each of ``groups`` (``sampler={"eta": 0.5}``, ``group_size=8``) updates the
    config's option group or value."""
    init = dict(yaml.safe_load(CONFIG.read_text())["model"]["init_args"])
    video = init.pop("video_evaluator")
    if video["class_path"] != "rlwg.evaluators.proxy_video.ProxyVideoQuality":
        raise ValueError(f"{CONFIG}: the probes expect ProxyVideoQuality, got {video['class_path']}")
    for name, value in groups.items():
        init[name] = {**init.get(name, {}), **value} if isinstance(value, dict) else value
    module = GRPOModule(**{**init, "world_model": world_model}, video_evaluator=ProxyVideoQuality())
    module.opt = module.configure_optimizers()
    return module


def contexts(regime: str = "seen", split: str = "train", cache_dir: str | None = None, num: int = 4) -> dict:
    """The first ``num`` contexts of ``regime``/``split`` as one batch (frames ``(num, 13, 3, 64, 64)``);
    the default 4 are the config's training contexts."""
    dm = SyntheticDataModule(
        regime="seen", num_train=num, num_val=num, num_eval=num, batch_size=4, cache_dir=cache_dir
    )
    dataset = dm.dataset(regime, split)
    return default_collate([dataset[i] for i in range(len(dataset))])


def add_train_contexts_argument(parser) -> None:
    """``--train-contexts N`` of a benchmark whose batches take 4 training contexts each."""
    parser.add_argument(
        "--train-contexts",
        type=int,
        default=4,
        help="training contexts (seen/train) the batches cycle through, 4 a batch; 4: the config's",
    )


def training_pool(num: int) -> dict:
    """The first ``num`` training contexts (``--train-contexts``), which :func:`batch_contexts` cycles."""
    if num < 4 or num % 4:
        raise SystemExit(f"--train-contexts must be a multiple of 4 (4 per batch), got {num}")
    return contexts(num=num)


def batch_contexts(pool: dict, b: int, per_batch: int = 4) -> dict:
    """Batch ``b``'s contexts: the next ``per_batch`` of ``pool`` in turn (a pool of 4 gives the config's
    same 4 every batch)."""
    n = pool["frames"].shape[0]
    first = (per_batch * b) % n
    return {
        k: v[first : first + per_batch] if torch.is_tensor(v) or isinstance(v, list) else v
        for k, v in pool.items()
    }


def _zscore(x: torch.Tensor, G: int) -> torch.Tensor:
    """Within-group z-score of one reward ``(N,)``, invalid rollouts 0 (eq. 10 for a single term)."""
    adv, _ = group_advantages({"r": x}, G)
    return adv


def iterate(module: GRPOModule, batch: dict, iteration: int, sign: float) -> dict[str, float]:
    """One iteration of ``GRPOModule.grpo_iteration`` (the library's own); ``sign`` 1 GRPO, -1 negated
    advantages, 0 the null control's random advantages (z-scored normals per group)."""
    source = {1: "group", -1: "negated", 0: "random"}[int(sign)]
    out = module.grpo_iteration(
        batch, iteration, module.opt, advantage_source=source, backward=lambda loss: loss.backward()
    )
    return {"sum": module.rewards.weighted_sum(out.scores)[out.valid].mean().item(), "kl": out.diag["kl_ref"]}


def _means(out: dict[str, torch.Tensor]) -> dict[str, float]:
    res = {k: v[torch.isfinite(v)].mean().item() for k, v in out.items()}
    res["readable"] = int(torch.isfinite(out["T"]).sum())
    return res


def cmd_sign(args) -> None:
    module, train, cf = build(args.world_model), contexts(), contexts("counterfactual", "eval")
    t0 = time.time()

    def report(tag):
        paired, table = module.score_contexts(train, 8, 7), module.score_contexts(cf, 2, 3)
        p, c = _means(paired), _means(table)
        print(
            f"{tag}: paired (4 x 8) sum {p['reward']:.2f} T {p['T']:.2f} R {p['R']:.2f} V {p['V']:.4f} "
            f"DTRI {p['DTRI']:.3f} readable {p['readable']}/32 | counterfactual table T {c['T']:.2f} "
            f"R {c['R']:.2f} readable {c['readable']}/8 [{time.time() - t0:.0f} s]",
            flush=True,
        )
        return paired["T"]

    before = report("before")
    for it in range(args.iters):
        r = iterate(module, train, it, args.sign)
        print(f"iteration {it}: summed reward {r['sum']:.2f}, kl_ref {r['kl']:.2e}", flush=True)
    after = report(f"after {args.iters} (sign {args.sign:+g})")
    ok = torch.isfinite(before) & torch.isfinite(after)
    corr = torch.corrcoef(torch.stack([before[ok], after[ok]]))[0, 1].item()
    print(f"per-rollout paired T, before vs after (same noise): correlation {corr:.3f} over {int(ok.sum())}")


@torch.no_grad()
def _window_rollout(module, batch, b, window, seed, G):
    """``G`` rollouts of context ``b`` from one initial noise; SDE noise (eta 1) at the steps in ``window``,
    the ODE step elsewhere; each step's noise is the one it has when every step is an SDE step."""
    model, ae = module.world_model.eval(), module.autoencoder
    ctx = ae.encode(batch["frames"][b : b + 1, 0][:, None]).repeat_interleave(G, 0)  # (G, C, 1, h, w)
    act = batch["actions"][b : b + 1].repeat_interleave(G, 0)  # (G, T-1, 6)
    shape = model.latent_shape(batch["frames"].shape[1], *batch["frames"].shape[-2:])
    x = torch.randn(shape, generator=torch.Generator().manual_seed(seed)).expand(G, *shape)
    x = torch.cat([ctx, x[:, :, 1:]], 2)  # (G, C, T', h, w)
    gens = _generators(seed, 2, range(G), "cpu")
    ts = timesteps(module.options.sampler.num_steps, module.options.sampler.shift)
    for k in range(module.options.sampler.num_steps):
        v = predict(model, x, ts[k], ctx, act).float()  # (G, C, T', h, w)
        noise = torch.stack([torch.randn(shape, generator=g) for g in gens])
        step = (
            sde_step(v, x, ts[k], ts[k + 1], eta=1.0, noise=noise)
            if k in window
            else ode_step(v, x, ts[k], ts[k + 1])
        )
        x = step.x_next
    zeros = torch.zeros(1, G)
    return Trajectory(x[None], x[None], zeros, ts, zeros, ae.decode(x), ctx, act, G, 1.0, "flow_grpo", 0.0)


def cmd_window(args) -> None:
    module, train, G = build(args.world_model), contexts(), 8
    windows = {
        "none (ODE)": [],
        "0-2": [0, 1, 2],
        "3-5": [3, 4, 5],
        "6-8": [6, 7, 8],
        "9": [9],
        "0-5": list(range(6)),
        "all": list(range(10)),
    }
    for name, window in windows.items():
        sd_T, sd_R, mean_T = [], [], []
        for b in range(train["frames"].shape[0]):
            traj = _window_rollout(module, train, b, window, 1000 + b, G)
            one = {k: (v[b : b + 1] if torch.is_tensor(v) else v) for k, v in train.items()}
            s = module.metric_rewards(traj, one, module.evaluate(traj.video))
            T, R = -s["trans"], -s["rot"]
            ok = torch.isfinite(T)
            sd_T.append(T[ok].std(correction=0).item())
            sd_R.append(R[ok].std(correction=0).item())
            mean_T.append(T[ok].mean().item())
        f = lambda xs: sum(xs) / len(xs)
        print(
            f"SDE at {name:>10}: within-group sd T {f(sd_T):.2f} "
            f"(per context {[round(x, 2) for x in sd_T]}), sd R {f(sd_R):.3f}, mean T {f(mean_T):.2f}",
            flush=True,
        )


def cmd_table_noise(args) -> None:
    module = build(args.world_model)
    for regime in ("counterfactual", "seen"):
        batch, table = contexts(regime, "eval"), []
        for stream in [3, *range(10, 19)]:  # 3 is BeforeAfterTable's
            T = module.score_contexts(batch, 2, stream)["T"]
            table.append(T[torch.isfinite(T)].mean().item())
            print(
                f"{regime} stream {stream}: T per rollout {[round(x, 1) for x in T.tolist()]} "
                f"mean {table[-1]:.2f}",
                flush=True,
            )
        t = torch.tensor(table)
        print(
            f"{regime}: table T over {len(table)} streams mean {t.mean():.2f} sd {t.std():.2f} "
            f"min {t.min():.2f} max {t.max():.2f}",
            flush=True,
        )


def cmd_truth(args) -> None:
    module = build(args.world_model)
    torch.manual_seed(0)  # the pixel noise
    for regime, split in (("seen", "train"), ("seen", "eval"), ("counterfactual", "eval")):
        batch = contexts(regime, split)
        for noise in (0.0, 0.02, 0.05):
            video = (batch["frames"] + noise * torch.randn_like(batch["frames"])).clamp(0, 1)
            s = module.metric_rewards(
                SimpleNamespace(video=video, group_size=1), batch, module.evaluate(video)
            )
            T, R, V = (-s["trans"]).tolist(), (-s["rot"]).tolist(), s["video"].tolist()
            print(
                f"{regime}/{split} true renders + noise {noise}: T {[round(x, 2) for x in T]} "
                f"R {[round(x, 2) for x in R]} V {[round(x, 3) for x in V]}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["sign", "window", "table-noise", "truth"])
    parser.add_argument("--world-model", default="sft_default")
    parser.add_argument("--sign", type=float, default=1.0, choices=[1.0, -1.0, 0.0])
    parser.add_argument("--iters", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    {
        "sign": cmd_sign,
        "window": cmd_window,
        "table-noise": cmd_table_noise,
        "truth": cmd_truth,
    }[args.command](args)


if __name__ == "__main__":
    main()
