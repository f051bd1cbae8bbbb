"""How well does a world model denoise true clips, flow time by flow time? One call on noised clips.

For ``--sequences`` held-out clips of the synthetic world (``--regime`` / ``--split``) and each flow time
``t`` of ``--times``, the generated frames are noised, ``x_t = (1 - t) x_0 + t eps`` (the context frame stays
clean, as in SFT), and every model of ``--models`` gives its clean estimate ``x0_hat = x_t - t v`` from one
call. The same noise for every model. Per model and ``t``, over the generated frames:

- ``mse``: ``x0_hat`` against the true frames, in pixels in [0, 1] (and as PSNR);
- ``noise corr``: the correlation of the error with ``eps``; an estimate that removes all of the noise
  it can leaves an error that does not follow the noise, so a value near 1 says the noise went through;
- ``hf share``: the share of the error's energy above the 4 x 4-pixel block mean (detail and grain).

``--ablate`` also runs every model with the commanded translation zeroed and with the rotation zeroed (the
same noise): how much worse its estimate gets is what that part of the command is worth to the model at
that noise level (0: the model does not use it).

Two denoisers with no network are the references, computed from their definitions: ``no denoising``
(``x0_hat = x_t``) and the Gaussian posterior mean around the context frame (``x0 = c + r``, ``r ~ N(0,
s^2)`` per pixel, ``s = --residual-std``), which is what ``context_edm`` computes at zero output.
Prints a table and writes JSON::

    python benchmarks/denoise_profile.py --models sft_default --sequences 16 \
        --out benchmarks/results/denoise_profile_cpu.json
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # benchmarks/kernels.py would shadow the PyPI package `kernels`
sys.path.insert(0, str(ROOT))

from benchmarks.action_response import held_out, report, scaled  # noqa: E402
from benchmarks.grpo_throughput import hardware_name  # noqa: E402

TIMES = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 0.97, 0.999)  # 0.97, 0.999: where the sampler starts
NO_DENOISING, POSTERIOR = "no denoising", "posterior mean"
NO_TRANSLATION, NO_ROTATION = ", translation zeroed", ", rotation zeroed"


def block_mean(x: torch.Tensor, k: int = 4) -> torch.Tensor:
    """Each ``k x k`` pixel block replaced by its mean: ``(B, C, T, h, w)`` -> same shape."""
    B, C, T, h, w = x.shape
    y = F.avg_pool2d(x.reshape(B, C * T, h, w), k)
    return F.interpolate(y, scale_factor=k, mode="nearest").reshape(B, C, T, h, w)


def scores(x0_hat: torch.Tensor, x0: torch.Tensor, eps: torch.Tensor) -> dict:
    """Error measures of clean estimates over the generated frames (latents in [-1, 1])."""
    err = (x0_hat - x0)[:, :, 1:].double()  # (B, C, T'-1, h, w)
    e = eps[:, :, 1:].double()
    mse = (err / 2).square().mean().item()  # pixels in [0, 1]
    return {
        "mse": mse,
        "psnr": -10 * math.log10(max(mse, 1e-12)),
        "noise_corr": ((err * e).sum() / (err.norm() * e.norm()).clamp_min(1e-30)).item(),
        "hf_share": ((err - block_mean(err)).square().sum() / err.square().sum().clamp_min(1e-30)).item(),
    }


def posterior_mean(x_t: torch.Tensor, context: torch.Tensor, t: float, s: float) -> torch.Tensor:
    """``E[x0 | x_t, c]`` for ``x0 = c + r``, ``r ~ N(0, s^2)``, ``x_t = (1 - t) x0 + t eps``."""
    k = (1 - t) * s**2 / ((1 - t) ** 2 * s**2 + t**2)
    return context + k * (x_t - (1 - t) * context)


def run(args) -> dict:
    from rlwg.diffusion.rollout import CONTEXT_T, NUM_CONTEXT_FRAMES, predict
    from rlwg.diffusion.schedule import add_noise
    from rlwg.models import PixelAutoencoder, load_world_model

    device = torch.device(args.device)
    data = held_out(args.regime, args.split, args.sequences, device)
    actions = data["actions"]  # (B, T-1, 6)
    x0 = PixelAutoencoder().encode(data["frames"])  # (B, 3, T, H, W)
    context = x0[:, :, :1]
    models = {name: load_world_model(name, device=device) for name in args.models}
    gen = torch.Generator(device=device).manual_seed(args.seed)
    commands = [("", actions)]
    if args.ablate:
        commands += [(NO_TRANSLATION, scaled(actions, trans=0.0)), (NO_ROTATION, scaled(actions, rot=0.0))]
    names = [name + label for name in args.models for label, _ in commands]
    rows: dict[str, dict[str, dict]] = {name: {} for name in (*names, NO_DENOISING, POSTERIOR)}
    for t in args.times:
        eps = torch.randn(x0.shape, device=device, generator=gen)
        sigma = torch.full(x0.shape[:1] + x0.shape[2:3], float(t), device=device)  # (B, T')
        sigma[:, :NUM_CONTEXT_FRAMES] = CONTEXT_T  # the context stays clean, as in SFT and sampling
        x_t = add_noise(x0, eps, sigma)
        rows[NO_DENOISING][str(t)] = scores(x_t, x0, eps)
        rows[POSTERIOR][str(t)] = scores(posterior_mean(x_t, context, t, args.residual_std), x0, eps)
        for name, model in models.items():
            for label, a in commands:
                with torch.no_grad():
                    v = predict(model, x_t, t, context, a).float()
                rows[name + label][str(t)] = scores(x_t - t * v, x0, eps)
    return {
        "benchmark": "denoise_profile",
        "hardware": hardware_name(args.device),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "models": list(args.models),
        "regime": args.regime,
        "split": args.split,
        "sequences": args.sequences,
        "times": list(args.times),
        "residual_std": args.residual_std,
        "ablate": args.ablate,
        "seed": args.seed,
        "rows": rows,
    }


def table(out: dict) -> str:
    lines = [
        f"one-step denoising of {out['sequences']} {out['regime']}/{out['split']} clips, {out['hardware']}",
        "| denoiser | t | MSE | PSNR (dB) | noise corr | hf share |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, by_t in out["rows"].items():
        for t, r in by_t.items():
            lines.append(
                f"| {name} | {float(t):.2f} | {r['mse']:.4f} | {r['psnr']:.1f} | {r['noise_corr']:+.3f} "
                f"| {r['hf_share']:.2f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["sft_default"], help="shipped names or exported weights")
    p.add_argument("--sequences", type=int, default=16)
    p.add_argument("--regime", default="seen")
    p.add_argument("--split", default="eval")
    p.add_argument("--times", type=float, nargs="+", default=list(TIMES))
    p.add_argument("--residual-std", type=float, default=0.5, help="s of the posterior-mean reference")
    p.add_argument("--ablate", action="store_true", help="also with the translation / the rotation zeroed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.sequences < 1:
        p.error("--sequences must be >= 1")
    if not all(0 < t < 1 for t in args.times):
        p.error(f"--times must lie strictly between 0 and 1, got {args.times}")
    if not args.residual_std > 0:
        p.error("--residual-std must be > 0")
    return report(run(args), table, args.out)


if __name__ == "__main__":
    main()
