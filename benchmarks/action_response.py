"""Does a world model respond to its actions? The 3D evaluator's reading of rollouts under scaled commands.

For each of ``--sequences`` held-out contexts (synthetic world, ``--regime`` / ``--split``), the model is
sampled (``--eta``, 0 = the ODE, the same noise for every command) under the command with its translation
scaled by 0, 1 and 2 (rotation as commanded), and under the command with its rotation scaled by 0, 1 and 2
(translation as commanded). The shipped 3D evaluator reads each rollout:

- translation: ``a(s) = <t_read, t_cmd> / |t_cmd|^2`` at the last frame, the read motion along the
  unscaled command in units of it; the **response** is ``(a(2) - a(0)) / 2`` (1: moves as commanded,
  0: ignores the commanded translation);
- rotation: the read angle of the last frame's rotation in units of the commanded angle, the same way.

The same readings of the **true renders** are the reference (translation only: the world is re-rendered
with its speed scaled, ``RenderOptions.speed_scale``; that scales ``x, z`` of the path, not the bob), so
the evaluator's own error is measured beside the model's.

Without the evaluator, in pixels: the change of the model's video from translation scale 0 to 2,
``d_model``, regressed on the change of the true renders from speed 0 to 2, ``d_true``, over the later
frames: ``beta = <d_model, d_true> / |d_true|^2`` (1: the video changes as the world does; 0: it changes,
if at all, in another way), and ``|d_model| / |d_true|`` (how much it changes).

Mean and 95 % t-interval over sequences; prints a table and writes JSON::

    python benchmarks/action_response.py --model sft_default --sequences 12 \
        --out benchmarks/results/action_response_cpu.json
"""

from __future__ import annotations

import argparse
import json
import math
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

from benchmarks.grounding_paired import t975  # noqa: E402
from benchmarks.grpo_throughput import hardware_name  # noqa: E402

SCALES = (0.0, 1.0, 2.0)


def interval(values: list[float]) -> dict:
    n = len(values)
    mean = statistics.fmean(values)
    half = t975(n - 1) * statistics.stdev(values) / math.sqrt(n) if n > 1 else float("nan")
    return {"mean": mean, "half_width": half, "n": n}


def along(t_read: torch.Tensor, t_cmd: torch.Tensor) -> torch.Tensor:
    """Read translation of the last frame along the command, in units of the command: ``(B,)``."""
    d = t_cmd[:, -1]  # (B, 3)
    return (t_read[:, -1] * d).sum(-1) / d.square().sum(-1).clamp_min(1e-12)


def angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle of the last frame's pose ``(B, T, 3, 3) -> (B,)``."""
    from rlwg.ops import so3_geodesic

    last = R[:, -1]
    return so3_geodesic(last, torch.eye(3, dtype=last.dtype, device=last.device).expand_as(last))


def pixel_response(d_model: torch.Tensor, d_true: torch.Tensor) -> tuple[list[float], list[float]]:
    """Per video ``(B, T, 3, H, W)`` changes over frames 1..: ``beta = <d_model, d_true> / |d_true|^2`` and
    ``|d_model| / |d_true|``."""
    dm, dt = d_model[:, 1:].flatten(1).double(), d_true[:, 1:].flatten(1).double()  # (B, n)
    norm2 = dt.square().sum(-1).clamp_min(1e-30)
    return ((dm * dt).sum(-1) / norm2).tolist(), (dm.norm(dim=-1) / norm2.sqrt()).tolist()


def scaled(actions: torch.Tensor, trans: float = 1.0, rot: float = 1.0) -> torch.Tensor:
    """``actions (B, T-1, 6)`` (absolute x, y, z, roll, pitch, yaw) with translation and rotation scaled."""
    out = actions.clone()
    out[..., :3] *= trans
    out[..., 3:] *= rot
    return out


def held_out(regime: str, split: str, n: int, device) -> dict[str, torch.Tensor]:
    """Sequences ``0 .. n-1`` of the synthetic ``regime`` / ``split``, each field stacked: ``frames (n, T, 3,
    H, W)``, ``actions (n, T-1, 6)``, ``t (n, T, 3)``, ``R (n, T, 3, 3)``."""
    from rlwg.data.synthetic import sample_sequence

    seqs = [sample_sequence(regime, split, i, device=device) for i in range(n)]
    return {k: torch.stack([s[k] for s in seqs]).to(device) for k in ("frames", "actions", "t", "R")}


def run(args) -> dict:
    from rlwg.data.synthetic import sample_sequence
    from rlwg.diffusion.rollout import rollout
    from rlwg.evaluators.tiny_geometry import load_pretrained
    from rlwg.models import PixelAutoencoder, load_world_model

    device = torch.device(args.device)
    n = args.sequences
    data = held_out(args.regime, args.split, n, device)
    frames, actions, t_cmd, R_cmd = data["frames"], data["actions"], data["t"], data["R"]
    evaluator = load_pretrained(device=device)
    model = load_world_model(args.model, device=device)
    ae = PixelAutoencoder()
    t0 = time.perf_counter()

    def read(video: torch.Tensor):
        est = evaluator(video.float().clamp(0, 1))
        return est.t, est.R

    def sample(a: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            traj = rollout(model, ae, frames[:, 0], a, 1, num_steps=args.steps, eta=args.eta, seed=args.seed)
        return traj.video

    cmd_angle = angle(R_cmd).clamp_min(1e-6)  # (B,)
    rows = {"model": {"translation": {}, "rotation": {}}, "truth": {"translation": {}}}
    videos = {}  # (who, scale) -> (B, T, 3, H, W) at the ends of the translation range
    for s in SCALES:
        video = sample(scaled(actions, trans=s))
        t_read, _ = read(video)
        rows["model"]["translation"][s] = along(t_read, t_cmd).tolist()
        _, R_read = read(sample(scaled(actions, rot=s)))
        rows["model"]["rotation"][s] = (angle(R_read) / cmd_angle).tolist()
        truth = torch.stack(
            [
                sample_sequence(args.regime, args.split, i, speed_scale=(s, s), device=device)["frames"]
                for i in range(n)
            ]
        ).to(device)
        t_true, _ = read(truth)
        rows["truth"]["translation"][s] = along(t_true, t_cmd).tolist()
        if s in (SCALES[0], SCALES[-1]):
            videos["model", s], videos["truth", s] = video.float(), truth.float()
    seconds = time.perf_counter() - t0
    lo, hi = SCALES[0], SCALES[-1]
    beta, ratio = pixel_response(
        videos["model", hi] - videos["model", lo], videos["truth", hi] - videos["truth", lo]
    )

    summary = {}
    for who, kinds in rows.items():
        for kind, by_scale in kinds.items():
            a0, a1, a2 = (by_scale[s] for s in SCALES)
            response = [(y - x) / 2 for x, y in zip(a0, a2)]
            summary[f"{who}/{kind}"] = {
                "at_1": interval(a1),
                "at_0": interval(a0),
                "at_2": interval(a2),
                "response": interval(response),
            }
    summary["model/translation (pixels)"] = {"beta": interval(beta), "norm_ratio": interval(ratio)}
    return {
        "benchmark": "action_response",
        "hardware": hardware_name(args.device),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "model": args.model,
        "regime": args.regime,
        "split": args.split,
        "sequences": n,
        "steps": args.steps,
        "eta": args.eta,
        "seed": args.seed,
        "seconds": seconds,
        "per_sequence": {
            w: {k: {str(s): v for s, v in d.items()} for k, d in kinds.items()} for w, kinds in rows.items()
        },
        "summary": summary,
    }


def table(out: dict) -> str:
    def cell(x: dict) -> str:
        return f"{x['mean']:+.2f} +- {x['half_width']:.2f}"

    lines = [
        f"{out['model']} on {out['sequences']} {out['regime']}/{out['split']} contexts, eta {out['eta']}, "
        f"{out['steps']} steps, {out['hardware']} ({out['seconds']:.0f} s)",
        "| reading | at scale 0 | at scale 1 | at scale 2 | response (a(2) - a(0)) / 2 |",
        "|---|---:|---:|---:|---:|",
    ]
    pixels = None
    for key, row in out["summary"].items():
        if "beta" in row:
            pixels = row
            continue
        cells = " | ".join(cell(row[k]) for k in ("at_0", "at_1", "at_2", "response"))
        lines.append(f"| {key} | {cells} |")
    if pixels is not None:
        lines.append(
            f"in pixels, translation 0 -> 2 against the true renders' change: beta {cell(pixels['beta'])}, "
            f"|d model| / |d true| {cell(pixels['norm_ratio'])}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="sft_default", help="shipped name or exported .safetensors")
    p.add_argument("--sequences", type=int, default=12)
    p.add_argument("--regime", default="seen")
    p.add_argument("--split", default="eval")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--eta", type=float, default=0.0, help="0: the ODE (the same sample under every command)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if args.sequences < 2:
        p.error("--sequences must be >= 2 (an interval needs two)")
    if args.steps < 1 or not math.isfinite(args.eta) or args.eta < 0:
        p.error("--steps must be >= 1 and --eta a finite number >= 0")
    return report(run(args), table, args.out)


def report(out: dict, table, path: Path | None) -> dict:
    """Print ``table(out)`` and, given ``path``, write ``out`` there as JSON; returns ``out``."""
    print(table(out))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
