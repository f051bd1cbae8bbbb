"""The three hot kernels of the method as PyTorch custom ops under ``rlwg::``, with a pure-PyTorch
fallback (``rlwg.ops.reference``).

- ``dtri_counts``: depth temporal reprojection inlier / valid counts (the DTRI reward).
- ``so3_geodesic``: geodesic angle between rotations (the rotation reward and metrics).
- ``gaussian_logprob``: per-sample Gaussian log-density of an SDE step (the GRPO policy ratio).

``backend_info()`` says, per op and device type, which implementation runs and why.
"""

from rlwg.ops.ops import backend_info, dtri_counts, gaussian_logprob, so3_geodesic

__all__ = ["backend_info", "dtri_counts", "gaussian_logprob", "so3_geodesic"]
