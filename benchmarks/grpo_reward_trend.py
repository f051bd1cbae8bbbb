"""The reward trend of a GRPO run from its CSV log: first 10 % of iterations versus last 10 %.

    python benchmarks/grpo_reward_trend.py runs/grpo/csv/version_0/metrics.csv

Prints, for the first and the last ``max(1, round(0.1 n))`` of the ``n`` logged iterations, the mean
of ``reward/sum/mean`` (the summed reward of an iteration's readable rollouts; iterations with none
are skipped and counted), of each reward term and of ``invalid_ratio``, and the same for the halves.
"""

from __future__ import annotations

import argparse
import csv
import math


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def trend(path: str, fraction: float = 0.1) -> dict[str, dict[str, float]]:
    """``{window: {key: mean}}`` for the windows ``first``, ``last``, ``first_half``, ``second_half``."""
    rows = [r for r in csv.DictReader(open(path)) if r.get("reward/sum/mean", "") != ""]
    rows.sort(key=lambda r: int(r["step"]))
    n = len(rows)
    if n == 0:
        raise ValueError(f"{path} has no logged training iterations (no reward/sum/mean column values)")
    k = max(1, round(fraction * n))
    keys = ["reward/sum/mean"] + sorted(
        c for c in rows[0] if c.startswith("reward/") and c.endswith("/mean") and c != "reward/sum/mean"
    )
    keys += ["invalid_ratio", "kl_ref"]
    windows = {
        "first": rows[:k],
        "last": rows[-k:],
        "first_half": rows[: n // 2],
        "second_half": rows[n // 2 :],
    }
    out = {}
    for name, window in windows.items():
        stats = {
            key: _mean([float(r[key]) if r.get(key, "") != "" else math.nan for r in window]) for key in keys
        }
        stats["iterations"] = len(window)
        stats["unreadable_iterations"] = sum(not math.isfinite(float(r["reward/sum/mean"])) for r in window)
        out[name] = stats
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics", help="a CSVLogger metrics.csv of a GRPO run")
    parser.add_argument("--fraction", type=float, default=0.1)
    args = parser.parse_args()
    result = trend(args.metrics, args.fraction)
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
