import pytest
import torch

import rlwg.ops as ops
from rlwg.ops import reference

HAS_EXT = ops.ops.EXTENSION.source is not None


@pytest.fixture(params=["extension", "reference"])
def impl(request):
    """Both implementations behind the public API: the compiled ops and the PyTorch fallback."""
    if request.param == "extension":
        if not HAS_EXT:
            pytest.skip(f"rlwg extension not loaded: {ops.ops.EXTENSION.detail}")
        return ops
    return reference


@pytest.fixture
def poison():
    """Fill every fresh allocation (at::empty, torch.empty) with NaN / max-int while the test runs,
    so a kernel that leaves an output element (or a scratch row) unwritten gives a wrong answer."""
    was_det, was_fill = (
        torch.are_deterministic_algorithms_enabled(),
        torch.utils.deterministic.fill_uninitialized_memory,
    )
    torch.use_deterministic_algorithms(True)
    torch.utils.deterministic.fill_uninitialized_memory = True
    yield
    torch.use_deterministic_algorithms(was_det)
    torch.utils.deterministic.fill_uninitialized_memory = was_fill
