"""Session-4 sampler sweep of the shipped SFT model: the regime table of ``python -m rlwg.sft_psnr``
plus the proxy video quality of the same rollouts.

For each ``(weights, num_steps, cfg_scale)`` it runs ``rlwg.training.sft.evaluate_regimes`` unchanged
(so its PSNR rows are the CLI's numbers, same sequences, same seed) and, by wrapping
``rollout_psnr``, keeps the rollout videos ``(B, T, 3, H, W)`` of each regime to score them with
``ProxyVideoQuality``: ``s_vis``, ``s_mot`` and ``V = 0.5 s_vis + 0.5 s_mot`` (paper 3.2 (4)), mean
over the B sequences. The true renders of the regime are scored too (row ``true render``), as the
level a perfect model would reach. Library code is not modified; the wrapper is undone on exit.

    .venv/bin/python benchmarks/results/sft_session4_sweep.py --weights W.safetensors --cfg 0 1 2 \
        --steps 10 --out /tmp/sweep.jsonl
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import rlwg.training.sft as sft
from rlwg.evaluators.proxy_video import ProxyVideoQuality
from rlwg.models import load_world_model


def run(weights: str, steps: int, cfg: float, num: int, cache_dir: str) -> dict:
    """One setting: ``{"rows": [...regime rows...], "proxy": {regime: {s_vis, s_mot, V}}, "wall_s"}``."""
    model = load_world_model(weights)
    videos: list[torch.Tensor] = []
    targets: list[torch.Tensor] = []
    original = sft.rollout_psnr

    def keep(model_, ae, frames, actions, *args, **kw):
        out = original(model_, ae, frames, actions, *args, **kw)
        videos.append(out["video"])
        targets.append(frames)
        return out

    sft.rollout_psnr = keep
    t0 = time.perf_counter()
    try:
        rows = sft.evaluate_regimes(
            model,
            num=num,
            split="eval",
            cache_dir=cache_dir,
            sampling=sft.ValidationOptions(num_steps=steps, cfg_scale=cfg),
        )
    finally:
        sft.rollout_psnr = original
    wall = time.perf_counter() - t0
    proxy = ProxyVideoQuality()
    scores = {}
    for regime, video, frames in zip(sft.EVAL_ROWS, videos, targets, strict=True):
        for name, v in ((regime, video), (f"{regime} true render", frames)):
            s = proxy(v)
            scores[name] = {
                "s_vis": s.s_vis.mean().item(),
                "s_mot": s.s_mot.mean().item(),
                "V": (0.5 * s.s_vis + 0.5 * s.s_mot).mean().item(),
            }
    table = []
    for r in rows:
        if "value" in r:
            table.append({"regime": r["regime"], "value": r["value"].mean().item()})
            continue
        gain = r["psnr"] - r["psnr_copy_x0"]
        table.append(
            {
                "regime": r["regime"],
                "psnr": r["psnr"].mean().item(),
                "psnr_copy_x0": r["psnr_copy_x0"].mean().item(),
                "gain": gain.mean().item(),
                "gain_std": gain.std().item(),
                "gain_per_sequence": [round(x, 4) for x in gain.tolist()],
            }
        )
    return {"rows": table, "proxy": scores, "wall_s": wall}


def table(path: str) -> str:
    """Markdown table of a JSON-lines file written by this script: one row per setting."""
    lines = [
        "| weights | n | steps | cfg | seen | counterfactual | unseen | mirror_control | mirror diff "
        "| s_vis seen | s_mot seen | V seen | V cf | V unseen | wall (s) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for line in open(path):
        r = json.loads(line)
        g = {x["regime"]: x for x in r["rows"]}
        cell = [f"{g[k]['gain']:+.2f} ± {g[k]['gain_std']:.2f}" for k in (*sft.EVAL_ROWS, "mirror_control")]
        px = r["proxy"]
        lines.append(
            f"| {r['weights']} | {r['num']} | {r['steps']} | {r['cfg']:g} | " + " | ".join(cell) + " | "
            f"{g['mirror_vs_original_mean_abs_diff']['value']:.4f} | {px['seen']['s_vis']:.3f} | "
            f"{px['seen']['s_mot']:.3f} | {px['seen']['V']:.3f} | {px['counterfactual']['V']:.3f} | "
            f"{px['unseen']['V']:.3f} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--table", default=None, help="print the markdown table of this JSON-lines file and exit")
    p.add_argument("--weights")
    p.add_argument("--label", default=None)
    p.add_argument("--steps", type=int, nargs="+", default=[10])
    p.add_argument("--cfg", type=float, nargs="+", default=[0.0])
    p.add_argument("--num", type=int, default=16)
    p.add_argument("--cache-dir", default="runs/cache")
    p.add_argument("--out", help="JSON lines, appended")
    a = p.parse_args()
    if a.table:
        print(table(a.table))
        return
    if not (a.weights and a.out):
        p.error("--weights and --out are needed unless --table is given")
    for steps in a.steps:
        for cfg in a.cfg:
            rec = run(a.weights, steps, cfg, a.num, a.cache_dir)
            rec.update(
                weights=a.label or a.weights, steps=steps, cfg=cfg, num=a.num, threads=torch.get_num_threads()
            )
            with open(a.out, "a") as f:
                f.write(json.dumps(rec) + "\n")
            seen = rec["rows"][0]
            print(
                f"{rec['weights']} steps {steps} cfg {cfg:g}: seen {seen['gain']:+.2f} "
                f"s_vis {rec['proxy']['seen']['s_vis']:.3f} ({rec['wall_s']:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
