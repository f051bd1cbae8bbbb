"""Pre-render synthetic clips into a dataset cache on the GPU, for a wall-clock budget.

Several processes can share one cache. Each claims the lowest index no process has claimed yet (an
exclusively created file under the cache's ``claims/``), so fast and slow renderers (GPU and CPU) fill one
contiguous prefix at their combined rate (``--worker`` / ``--workers`` only name the process in its log
line). ``--until`` is an absolute deadline
(seconds since the epoch): processes started at different times stop together, their start-up included.
``--count`` prints the length of the contiguous prefix (what ``num_train`` may be set to without any clip
being rendered later, on the CPU, during training).

    python benchmarks/gpu/prerender.py --cache-dir /tmp/cache --worker 0 --workers 3 --budget-s 70
    python benchmarks/gpu/prerender.py --cache-dir /tmp/cache --count
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from rlwg.data.synthetic import SyntheticSequenceDataset


def claimed(folder: Path, limit: int):
    """The indices ``0 .. limit-1`` this process claims first, in order: each one exactly once over all the
    processes that share ``folder`` (an index is claimed by creating ``<index>`` there exclusively)."""
    folder.mkdir(parents=True, exist_ok=True)
    for index in range(limit):
        try:
            os.close(os.open(folder / f"{index:07d}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            continue
        yield index


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache-dir", required=True)
    p.add_argument("--regime", default="seen")
    p.add_argument("--split", default="train")
    p.add_argument("--max-clips", type=int, default=40000)
    p.add_argument("--worker", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--budget-s", type=float, default=60.0, help="seconds from this process's first clip")
    p.add_argument("--until", type=float, default=None, help="absolute deadline, seconds since the epoch")
    p.add_argument("--device", default="cuda")
    p.add_argument("--count", action="store_true", help="print the contiguous cached prefix and exit")
    p.add_argument(
        "--speed-scale", type=float, nargs=2, default=(1.0, 1.0), metavar=("LO", "HI"),
        help="RenderOptions.speed_scale of the clips (in the cache key: the SFT run must pass the same)",
    )  # fmt: skip
    a = p.parse_args()
    scale = tuple(a.speed_scale)
    ds = SyntheticSequenceDataset(
        a.regime, a.split, a.max_clips, cache_dir=a.cache_dir, device=a.device, speed_scale=scale
    )
    if a.count:
        n = 0
        while n < a.max_clips and (ds.cache / f"{n:07d}.pt").exists():
            n += 1
        print(n)
        return
    t0, n = time.time(), 0
    end = t0 + a.budget_s if a.until is None else min(t0 + a.budget_s, a.until)
    indices = claimed(ds.cache / "claims", a.max_clips)
    while time.time() <= end:  # the deadline before each claim: a claimed index is always rendered
        index = next(indices, None)
        if index is None:
            break
        ds[index]
        n += 1
    rate = n / (time.time() - t0)
    print(f"[prerender] worker {a.worker}/{a.workers}: {n} clips, {rate:.1f} clips/s", flush=True)


if __name__ == "__main__":
    main()
