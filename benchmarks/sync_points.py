"""Where the frozen 3D evaluator's call waits for the GPU: every host synchronisation of one
``TinyGeometryNet.__call__`` (``torch.cuda.set_sync_debug_mode("warn")``), grouped by the line of rlwg that
caused it. A call with none can be captured as a CUDA graph (``InferenceOptions(cuda_graph=True)``).

    python benchmarks/sync_points.py --videos 4 --variants plain cuda_graph --out /tmp/sync_points.json

Needs a CUDA device. Prints a table (variant, synchronisations, the rlwg lines) and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
import warnings
from collections import Counter
from pathlib import Path

import torch

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # benchmarks/kernels.py would shadow the PyPI package `kernels`
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.grpo_throughput import FAST_EVAL_OPTIONS, FAST_GRAPH_OPTIONS  # noqa: E402

VARIANTS = {  # the inference options; the grounding ones are grpo_throughput.py's fast_eval / fast_graph
    "plain": {"precision": "fp32"},
    "cuda_graph": {"precision": "fp32", "cuda_graph": True},
    "grounding": FAST_EVAL_OPTIONS,
    "grounding_graph": FAST_GRAPH_OPTIONS,
}


def rlwg_line(stack: list[traceback.FrameSummary]) -> str:
    """The innermost frame of the rlwg package in a warning's stack (``file:line function``)."""
    for frame in reversed(stack):
        if "/rlwg/" in frame.filename.replace("\\", "/"):
            path = frame.filename.replace("\\", "/").split("/rlwg/", 1)[1]
            return f"rlwg/{path}:{frame.lineno} {frame.name}"
    return "outside rlwg"


def count_syncs(net, video: torch.Tensor) -> Counter:
    """Host synchronisations of one evaluator call, by the rlwg line that caused them."""
    lines: Counter = Counter()
    original = warnings.showwarning

    def record(message, category, filename, lineno, file=None, line=None):
        if "synchroniz" in str(message).lower():
            lines[rlwg_line(traceback.extract_stack())] += 1
        else:
            original(message, category, filename, lineno, file, line)

    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.showwarning = record
            net(video)
    finally:
        torch.cuda.set_sync_debug_mode("default")
        warnings.showwarning = original
    torch.cuda.synchronize()
    return lines


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--videos", type=int, default=4)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("sync_points.py needs a CUDA device (host synchronisations exist only there)")
    from rlwg.data.synthetic import sample_sequence
    from rlwg.evaluators.tiny_geometry import load_pretrained

    video = torch.stack([sample_sequence("seen", "eval", i)["frames"] for i in range(args.videos)]).cuda()
    net = load_pretrained(device="cuda")
    out = {
        "device": torch.cuda.get_device_name(),
        "torch": torch.__version__,
        "videos": args.videos,
        "variants": {},
    }
    for name in args.variants:
        net.configure_inference(**VARIANTS[name])
        net(video)  # compile, capture: the counted call is a steady one
        net(video)
        lines = count_syncs(net, video)
        out["variants"][name] = {
            "options": VARIANTS[name],
            "syncs": sum(lines.values()),
            "lines": dict(lines),
        }
    print("| variant | host synchronisations per call | where (rlwg line: count) |")
    print("|---|---:|---|")
    for name, row in out["variants"].items():
        where = "; ".join(f"{k}: {v}" for k, v in sorted(row["lines"].items(), key=lambda kv: -kv[1]))
        print(f"| {name} | {row['syncs']} | {where or '-'} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
