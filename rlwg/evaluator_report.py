"""``python -m rlwg.evaluator_report``: the acceptance figures of a 3D evaluator.

Scores TinyGeometryNet (shipped weights, or ``--weights DIR/NAME``) on fresh clips of the synthetic
world's ``eval`` split (seeds disjoint from every training split) per regime, clean and under blur and
noise of growing strength, plus the fraction of pure-noise videos it calls valid; prints a table and
writes JSON (``--out``) and markdown tables (``--markdown``). ``--compare-network`` adds the
network-only figures (refinement off) on the clean clips.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from rlwg.data.synthetic import SyntheticSequenceDataset
from rlwg.evaluators.corruptions import gaussian_blur, gaussian_noise
from rlwg.evaluators.tiny_geometry import WEIGHTS_DIR, load_pretrained
from rlwg.metrics.functional.geometry_accuracy import geometry_errors, summarize
from rlwg.text_tables import markdown_table, print_table

CORRUPTIONS = {
    "clean": lambda v, s: v,
    "blur": gaussian_blur,
    "noise": lambda v, s: gaussian_noise(v, s, generator=torch.Generator(v.device).manual_seed(0)),
}
LEVELS = {"clean": [0.0], "blur": [0.5, 1.0, 1.5, 2.0], "noise": [0.02, 0.05, 0.1, 0.2]}


def load_clips(regime: str, num: int, device, workers: int = 0) -> dict[str, torch.Tensor]:
    """The first ``num`` clips of ``regime``'s ``eval`` split, stacked on ``device``."""
    loader = DataLoader(SyntheticSequenceDataset(regime, "eval", num), batch_size=8, num_workers=workers)
    batches = list(loader)
    return {k: torch.cat([b[k] for b in batches]).to(device) for k in ("frames", "depth", "R", "t", "K")}


@torch.no_grad()
def evaluate(
    net, batch: dict[str, torch.Tensor], levels=None, chunk: int = 64
) -> dict[str, dict[str, float]]:
    """Summaries per condition; ``levels`` maps a corruption name to its strengths (default ``LEVELS``)."""
    rows = {}
    for name, strengths in (levels or LEVELS).items():
        fn = CORRUPTIONS[name]
        for level in strengths:
            errs = []
            for i in range(0, batch["frames"].shape[0], chunk):
                part = {k: v[i : i + chunk] for k, v in batch.items()}
                errs.append(geometry_errors(net(fn(part["frames"], level)), part))
            merged = {k: torch.cat([e[k] for e in errs]) for k in errs[0]}
            rows[f"{name}_{level:g}" if name != "clean" else "clean"] = summarize(merged)
    return rows


COLUMNS = ("rot_err_last_deg", "trans_err_last_frac", "depth_absrel", "depth_coverage", "dtri_self", "valid")


def markdown(result: dict) -> str:
    """The figures of :func:`main`'s result as markdown tables (one row per regime and condition)."""
    lines = [
        f"# TinyGeometryNet figures: `{result['weights']}`",
        "",
        f"Device {result['device']}; fresh `eval` clips; pure noise valid fraction "
        f"{result['pure_noise_valid_fraction']:.3f}; meta: {json.dumps(result.get('meta', {}))}",
        "",
    ]
    header, rows = table_rows(result)
    return "\n".join(lines) + "\n" + markdown_table(header, rows, ["left"] * 4 + ["right"] * len(COLUMNS))


def table_rows(result: dict) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the figures: one row per evaluator variant, regime and condition."""
    header = ["evaluator", "regime", "condition", "clips", *COLUMNS]
    tables = [("shipped (network + refinement)", result["regimes"])]
    if "network_only" in result:
        tables.append(("network only", result["network_only"]))
    rows = [
        [name, regime, cond, str(result["num_clips"]), *(f"{row[c]:.4f}" for c in COLUMNS)]
        for name, regimes in tables
        for regime, conditions in regimes.items()
        for cond, row in conditions.items()
    ]
    return header, rows


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m rlwg.evaluator_report", description=__doc__.splitlines()[0])
    p.add_argument(
        "--weights", default=str(WEIGHTS_DIR / "tiny_geometry"), help="DIR/NAME of NAME.safetensors"
    )
    p.add_argument("--regimes", nargs="+", default=["seen", "unseen"])
    p.add_argument("--num", type=int, default=64, help="fresh eval clips per regime")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers rendering the clips")
    p.add_argument("--blur", type=float, nargs="*", default=LEVELS["blur"], help="blur sigmas, pixels")
    p.add_argument("--noise", type=float, nargs="*", default=LEVELS["noise"], help="noise sigmas")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    p.add_argument("--markdown", default=None, help="write the figures as markdown tables here")
    p.add_argument(
        "--compare-network", action="store_true", help="also score the network alone (no refinement), clean"
    )
    args = p.parse_args(argv)
    weights = Path(args.weights)
    net = load_pretrained(weights.name, device=args.device, directory=weights.parent)
    result = {"weights": str(weights), "num_clips": args.num, "device": args.device, "regimes": {}}
    meta_path = weights.parent / f"{weights.name}.json"
    meta = json.loads(meta_path.read_text())
    kept = ("train_seconds", "trained_steps", "clips_seen", "fresh_clips", "cumulative", "init_weights")
    result["meta"] = {k: meta[k] for k in kept if k in meta}  # cumulative: totals over continued runs
    bare = None
    if args.compare_network:
        bare = load_pretrained(weights.name, device=args.device, directory=weights.parent)
        bare.config = replace(bare.config, refine_iters=())
        result["network_only"] = {}
    for regime in args.regimes:
        start = time.time()
        clips = load_clips(regime, args.num, args.device, args.workers)
        result["regimes"][regime] = evaluate(
            net, clips, {"clean": [0.0], "blur": args.blur, "noise": args.noise}
        )
        if bare is not None:
            result["network_only"][regime] = evaluate(bare, clips, {"clean": [0.0]})
        print(f"{regime}: {args.num} clips in {time.time() - start:.1f} s")
    noise = torch.rand(args.num, 13, 3, 64, 64, generator=torch.Generator().manual_seed(1)).to(args.device)
    result["pure_noise_valid_fraction"] = float(net(noise).valid.float().mean())
    header, rows = table_rows(result)
    print_table(
        header, rows, title=f"TinyGeometryNet {weights}", align=["left"] * 4 + ["right"] * len(COLUMNS)
    )
    print(f"pure noise: valid fraction {result['pure_noise_valid_fraction']:.3f}")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    if args.markdown:
        Path(args.markdown).write_text(markdown(result))
    return result


if __name__ == "__main__":
    main()
