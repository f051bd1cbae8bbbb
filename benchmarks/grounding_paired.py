"""Paired differences of a grounding evaluation: each method against a reference method on the same sequences.

Reads the per-rollout records ``results.jsonl`` that ``python -m rlwg.evaluate`` writes (one record per
method, regime, sequence and rollout; every method sees the same sequences and rollout seeds) and, per regime
and metric (T, R, DTRI), averages each method's readable rollouts per sequence, then takes the difference to
the reference on every sequence both read: mean, 95 % interval over sequences (Student t), and how many
sequences entered. The image scores (V, and PSNR and SSIM where the records have a true video) average every
rollout, readable or not. The unreadable share (rollouts the 3D evaluator flagged) is compared the same way,
on every sequence. A difference whose interval holds 0 is inside the noise of this evaluation.

    python benchmarks/grounding_paired.py docs/results/grounding/eval_cpu/results.jsonl --reference sft \
        --out docs/results/grounding/eval_cpu/paired.json

Prints one table per reference (``--reference`` may repeat, e.g. ``sft`` and ``null``) and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
from collections import defaultdict
from pathlib import Path

GEOMETRY = ("T", "R", "DTRI")  # need a readable rollout
IMAGE = ("V", "psnr", "ssim")  # scored on every rollout
METRICS = GEOMETRY + IMAGE
Z975 = 1.959963984540054


# Student t 0.975 quantiles for df 1..15 (standard tables); above 15 a Cornish-Fisher expansion (within 1e-3)
T975_TABLE = (
    12.7062,
    4.3027,
    3.1824,
    2.7764,
    2.5706,
    2.4469,
    2.3646,
    2.3060,
    2.2622,
    2.2281,
    2.2010,
    2.1788,
    2.1604,
    2.1448,
    2.1314,
)


def t975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom."""
    if df <= 0:
        return math.nan
    if df <= len(T975_TABLE):
        return T975_TABLE[df - 1]
    z = Z975
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def interval(values: list[float]) -> dict:
    """Mean and 95 % t-interval half-width of ``values``."""
    n = len(values)
    if n == 0:
        return {"n": 0, "mean": math.nan, "half_width": math.nan}
    mean = sum(values) / n
    if n == 1:
        return {"n": 1, "mean": mean, "half_width": math.nan}
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return {"n": n, "mean": mean, "half_width": t975(n - 1) * math.sqrt(var / n)}


def per_sequence(records: list[dict]) -> dict:
    """(method, regime) -> sequence index -> {metric: mean over readable rollouts, "unreadable": share}."""
    acc: dict = defaultdict(lambda: defaultdict(lambda: {"n": 0, "bad": 0, **{m: [] for m in METRICS}}))
    for r in records:
        cell = acc[(r["checkpoint"], r["regime"])][r["index"]]
        cell["n"] += 1
        readable = bool(r.get("valid", False))
        cell["bad"] += not readable
        for m in METRICS if readable else IMAGE:
            if r.get(m) is not None and math.isfinite(r[m]):
                cell[m].append(float(r[m]))
    out: dict = {}
    for key, seqs in acc.items():
        out[key] = {}
        for index, cell in seqs.items():
            row = {m: (sum(cell[m]) / len(cell[m]) if cell[m] else None) for m in METRICS}
            row["unreadable"] = cell["bad"] / cell["n"]
            out[key][index] = row
    return out


def paired(seq: dict, method: str, reference: str, regime: str) -> dict:
    """Differences method - reference per metric, over the sequences both have a value for."""
    a, b = seq.get((method, regime), {}), seq.get((reference, regime), {})
    out = {}
    for metric in (*METRICS, "unreadable"):
        diffs = [
            a[i][metric] - b[i][metric]
            for i in sorted(set(a) & set(b))
            if a[i][metric] is not None and b[i][metric] is not None
        ]
        means = [a[i][metric] for i in a if a[i][metric] is not None]
        out[metric] = {"method_mean": interval(means)["mean"], **interval(diffs)}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, help="results.jsonl of python -m rlwg.evaluate")
    p.add_argument(
        "--reference", action="append", default=None, help="method to compare against (repeatable)"
    )
    p.add_argument("--out", type=Path, default=None, help="write the differences as JSON here")
    args = p.parse_args(argv)
    if not args.results.is_file():
        p.error(f"{args.results} is not a file: pass the results.jsonl that python -m rlwg.evaluate wrote")
    records = [json.loads(line) for line in args.results.read_text().splitlines() if line.strip()]
    if not records:
        p.error(f"{args.results} holds no records")
    seq = per_sequence(records)
    methods = list(dict.fromkeys(r["checkpoint"] for r in records))
    regimes = list(dict.fromkeys(r["regime"] for r in records))
    references = args.reference or ["sft"]
    for ref in references:
        if ref not in methods:
            p.error(f"--reference {ref!r} is not among the methods of {args.results}: {methods}")
    result = {
        "benchmark": "grounding_paired",
        "source": str(args.results),
        "hardware": f"{platform.machine()} (analysis only, no timing)",
        "methods": methods,
        "regimes": regimes,
        "differences": {},
    }
    for ref in references:
        result["differences"][ref] = {}
        print(
            f"\nmethod - {ref}, per regime: mean difference [95 % interval] (sequences); T, R lower is better"
        )
        print("| method | regime | T | R | DTRI | V | PSNR (dB) | SSIM | unreadable share |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
        for method in methods:
            if method == ref:
                continue
            result["differences"][ref][method] = {}
            for regime in regimes:
                d = paired(seq, method, ref, regime)
                result["differences"][ref][method][regime] = d

                def cell(x: dict, scale: float = 1.0) -> str:
                    if x["n"] == 0:
                        return "-"
                    return f"{scale * x['mean']:+.3f} ± {scale * x['half_width']:.3f} ({x['n']})"

                print(
                    f"| {method} | {regime} | {cell(d['T'])} | {cell(d['R'])} | {cell(d['DTRI'], 100)} | "
                    f"{cell(d['V'])} | {cell(d['psnr'])} | {cell(d['ssim'])} | {cell(d['unreadable'])} |"
                )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
