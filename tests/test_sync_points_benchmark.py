"""benchmarks/sync_points.py: the rlwg line of a stack, and a clear refusal without a CUDA device."""

import traceback

import pytest
import torch


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("sync_points")


def test_innermost_rlwg_frame_names_the_line(bench):
    stack = [
        traceback.FrameSummary("/repo/benchmarks/sync_points.py", 10, "main"),
        traceback.FrameSummary("/repo/rlwg/evaluators/tiny_geometry.py", 300, "__call__"),
        traceback.FrameSummary("/repo/rlwg/evaluators/refine.py", 87, "align_pair"),
        traceback.FrameSummary("/usr/lib/python3/site-packages/torch/functional.py", 5, "wrapper"),
    ]
    assert bench.rlwg_line(stack) == "rlwg/evaluators/refine.py:87 align_pair"
    assert bench.rlwg_line(stack[:1]) == "outside rlwg"


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for machines without CUDA")
def test_without_cuda_it_says_so(bench):
    with pytest.raises(SystemExit, match="needs a CUDA device"):
        bench.main(["--videos", "1"])
