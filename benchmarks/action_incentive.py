"""How much does the SFT loss reward reading each part of the command? The pixel cost of ignoring it.

A world model trained by denoising sees frame 0 and the command. One that ignores the commanded
translation can at best render the clip at a speed that does not depend on it; one that ignores the
commanded rotation can at best render it without the turn (turns of both signs are equally likely).
For ``--sequences`` clips of ``--regime`` / ``--split`` this renders each clip three ways with the exact
renderer and reports the mean squared pixel error of the future frames against the true clip:

- ``translation ignored``: the path's translation scaled to the data's mean forward speed (the speed a
  model that ignores the translation would render; ``--speed-scale`` widens the data's speeds as
  ``RenderOptions.speed_scale`` does in training);
- ``rotation ignored``: the rotation of the command set to 0, its translation kept;
- ``both ignored``: a still camera (copy-x0 in motion terms).

The ratio of the first two is the relative pull of the two on a model that reads neither well (a
denoising loss is a weighted sum of these pixel errors over noise levels). Mean and 95 % t-interval over
sequences; a table and JSON::

    python benchmarks/action_incentive.py --sequences 16 --out benchmarks/results/action_incentive_cpu.json
    python benchmarks/action_incentive.py --sequences 16 --speed-scale 0.25 2.0
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # benchmarks/kernels.py would shadow the PyPI package `kernels`
sys.path.insert(0, str(ROOT))

from benchmarks.action_response import interval, report, scaled  # noqa: E402
from benchmarks.grpo_throughput import hardware_name  # noqa: E402


def forward_speed(t: torch.Tensor) -> float:
    """Mean ground speed of a path ``t (T, 3)`` in metres per frame (x, z: the bob left out)."""
    xz = t[:, [0, 2]]
    return float((xz[1:] - xz[:-1]).norm(dim=-1).mean())


def run(args) -> dict:
    from rlwg.data.synthetic import RenderOptions
    from rlwg.data.synthetic.regimes import build_sequence
    from rlwg.data.synthetic.render import render
    from rlwg.geometry import actions_to_poses

    options = RenderOptions(speed_scale=tuple(args.speed_scale))
    K = options.intrinsics()
    t0 = time.perf_counter()
    specs = [build_sequence(args.regime, args.split, i, options) for i in range(args.sequences)]
    speeds = [forward_speed(s.t) for s in specs]
    mean_speed = sum(speeds) / len(speeds)

    def film(spec, actions: torch.Tensor) -> torch.Tensor:
        R, t = actions_to_poses(torch.cat([torch.zeros(1, 6), actions]))  # (T, 3, 3), (T, 3)
        frames, _ = render(spec.scene, R, t, K, options.height, options.width, ssaa=options.ssaa)
        return frames[1:]  # (T-1, 3, H, W): the frames a model predicts

    rows: dict[str, list[float]] = {"translation ignored": [], "rotation ignored": [], "both ignored": []}
    for spec, speed in zip(specs, speeds):
        truth = film(spec, spec.actions)
        a = spec.actions[None]  # (1, T-1, 6)
        variants = {
            "translation ignored": scaled(a, trans=mean_speed / max(speed, 1e-9))[0],
            "rotation ignored": scaled(a, rot=0.0)[0],
            "both ignored": scaled(a, trans=0.0, rot=0.0)[0],
        }
        for name, actions in variants.items():
            rows[name].append(float((film(spec, actions) - truth).square().mean()))
    ratio = [t / r for t, r in zip(rows["translation ignored"], rows["rotation ignored"])]
    spread = torch.tensor(speeds)
    return {
        "benchmark": "action_incentive",
        "hardware": hardware_name("cpu"),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "regime": args.regime,
        "split": args.split,
        "sequences": args.sequences,
        "speed_scale": list(args.speed_scale),
        "speed_m_per_frame": {"mean": mean_speed, "cv": float(spread.std() / spread.mean())},
        "seconds": time.perf_counter() - t0,
        "per_sequence": rows,
        "summary": {
            **{name: interval(v) for name, v in rows.items()},
            "translation / rotation": interval(ratio),
        },
    }


def table(out: dict) -> str:
    s = out["speed_m_per_frame"]
    lines = [
        f"{out['sequences']} {out['regime']}/{out['split']} clips, speed scale {out['speed_scale']}, speed "
        f"{s['mean']:.3f} m/frame (cv {s['cv']:.2f}), {out['hardware']} ({out['seconds']:.0f} s)",
        "| the model ignores | pixel MSE of the future frames | as PSNR (dB) |",
        "|---|---:|---:|",
    ]
    for name, row in out["summary"].items():
        if name == "translation / rotation":
            continue
        psnr = -10 * math.log10(max(row["mean"], 1e-12))
        lines.append(f"| {name.split()[0]} | {row['mean']:.5f} +- {row['half_width']:.5f} | {psnr:.1f} |")
    r = out["summary"]["translation / rotation"]
    lines.append(f"| ratio translation / rotation (per clip) | {r['mean']:.3f} +- {r['half_width']:.3f} | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", type=int, default=16)
    p.add_argument("--regime", default="seen")
    p.add_argument("--split", default="eval")
    p.add_argument("--speed-scale", type=float, nargs=2, default=(1.0, 1.0), metavar=("LO", "HI"))
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.sequences < 2:
        p.error("--sequences must be >= 2 (an interval needs two)")
    return report(run(args), table, args.out)


if __name__ == "__main__":
    main()
