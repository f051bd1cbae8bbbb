"""The reward trend of a GRPO run from its CSV log: first 10 % of iterations versus last 10 %.

    python benchmarks/grpo_reward_trend.py runs/grpo/csv/version_0/metrics.csv

Prints, for the first and the last ``max(1, round(0.1 n))`` of the ``n`` logged iterations, the mean
of ``reward/sum/mean`` (the summed reward of an iteration's readable rollouts; iterations with none
are skipped and counted), of each reward term and of ``invalid_ratio``, and the same for the halves.
"""

from __future__ import annotations

import argparse
import json
import math

from rlwg.evaluation.figures import read_metrics_csv


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def trend(path: str, fraction: float = 0.1) -> dict[str, dict[str, float]]:
    """``{window: {key: mean}}`` for the windows ``first``, ``last``, ``first_half``, ``second_half``."""
    series = {key: dict(points) for key, points in read_metrics_csv(path).items()}  # key -> {step: value}
    steps = sorted(series.get("reward/sum/mean", {}))  # the logged training iterations
    n = len(steps)
    if n == 0:
        raise ValueError(f"{path} has no logged training iterations (no reward/sum/mean column values)")
    k = max(1, round(fraction * n))
    terms = sorted(
        c for c in series if c.startswith("reward/") and c.endswith("/mean") and c != "reward/sum/mean"
    )
    keys = ["reward/sum/mean", *terms, "invalid_ratio", "kl_ref"]
    windows = {
        "first": steps[:k],
        "last": steps[-k:],
        "first_half": steps[: n // 2],
        "second_half": steps[n // 2 :],
    }
    out = {}
    for name, window in windows.items():
        columns = {key: [series.get(key, {}).get(step, math.nan) for step in window] for key in keys}
        stats = {key: _mean(values) for key, values in columns.items()}
        stats["iterations"] = len(window)
        stats["unreadable_iterations"] = sum(not math.isfinite(v) for v in columns["reward/sum/mean"])
        out[name] = stats
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics", help="a CSVLogger metrics.csv of a GRPO run")
    parser.add_argument("--fraction", type=float, default=0.1)
    parser.add_argument("--json", default=None, help="also write the windows to this JSON file")
    args = parser.parse_args()
    result = trend(args.metrics, args.fraction)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    keys = [k for k in result["first"] if k not in ("iterations", "unreadable_iterations")]
    print(
        f"{'window':<12} {'iters':>5} {'no-read':>7} "
        + " ".join(f"{k.replace('reward/', ''):>12}" for k in keys)
    )
    for name, stats in result.items():
        cells = " ".join(f"{stats[k]:>12.4g}" for k in keys)
        print(f"{name:<12} {stats['iterations']:>5} {stats['unreadable_iterations']:>7} {cells}")


if __name__ == "__main__":
    main()
