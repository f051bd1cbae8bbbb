"""The loading order of rlwg.ops: installed rlwg._C, else a JIT build of csrc/, else the reference."""

import os
import subprocess
import sys

import pytest
import torch
from _ops_helpers import HAS_EXT

import rlwg.ops as ops

PROBE = """
import json, sys, warnings
{prelude}
warnings.simplefilter("always")
import torch
import rlwg.ops as o
g = torch.Generator().manual_seed(0)
d = torch.rand(2, 12, 16, generator=g) + 1
K = torch.tensor([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]]).expand(2, 3, 3)
R = torch.eye(3).expand(2, 3, 3)
t = torch.tensor([[0.02, 0.0, 0.05], [0.0, -0.03, 0.1]])
counts = o.dtri_counts(d, d.flip(2), R, t, K, K)
x = torch.randn(2, 100, generator=g)
print(json.dumps({{"info": o.backend_info(), "counts": [c.tolist() for c in counts],
                  "lp": o.gaussian_logprob(x, 0.5 * x, 0.3).tolist(),
                  "angle": o.so3_geodesic(R, R).tolist()}}))
"""


def probe(env: dict, prelude: str = ""):
    """Import rlwg.ops in a fresh interpreter under ``env``; return its report and stderr."""
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(prelude=prelude)],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    import json

    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def test_disable_env_forces_reference_with_same_answers():
    forced, _ = probe({"RLWG_DISABLE_EXT": "1"})
    for name in ("dtri_counts", "so3_geodesic", "gaussian_logprob"):
        for dev in ("cpu", "cuda"):
            assert forced["info"][name][dev].startswith("pytorch reference (RLWG_DISABLE_EXT=1")
    default, _ = probe({"RLWG_DISABLE_EXT": "0"})
    assert forced["counts"] == default["counts"]
    torch.testing.assert_close(torch.tensor(forced["lp"]), torch.tensor(default["lp"]), rtol=1e-6, atol=0)
    assert forced["angle"] == default["angle"] == [0.0, 0.0]


@pytest.mark.skipif(not HAS_EXT or ops.ops.EXTENSION.source != "rlwg._C", reason="rlwg._C is not installed")
def test_installed_extension_is_named():
    info = ops.backend_info()
    for name in ("dtri_counts", "so3_geodesic", "gaussian_logprob"):
        assert info[name]["cpu"] == "rlwg._C (compiled, cpu)"
    assert "installed extension" in info["extension"]


BLOCK_INSTALLED = "sys.modules['rlwg._C'] = None  # as if rlwg._C were not installed"


def test_failed_build_warns_once_and_falls_back(tmp_path):
    env = {
        "RLWG_DISABLE_EXT": "0",
        "RLWG_JIT": "1",
        "CXX": "/nonexistent/c++",
        "RLWG_EXT_CACHE": str(tmp_path),
    }
    report, stderr = probe(env, prelude=BLOCK_INSTALLED)
    assert stderr.count("building csrc/ failed") == 1
    assert "JIT build failed" in report["info"]["extension"]
    assert report["info"]["dtri_counts"]["cpu"].startswith("pytorch reference")
    assert report["angle"] == [0.0, 0.0]


def test_jit_opt_out_uses_reference_silently(tmp_path):
    report, stderr = probe({"RLWG_DISABLE_EXT": "0", "RLWG_JIT": "0"}, prelude=BLOCK_INSTALLED)
    assert "RLWG_JIT=0" in report["info"]["extension"]
    assert "Warning" not in stderr


@pytest.mark.slow
def test_jit_build_compiles_once_then_loads_from_cache(tmp_path):
    env = {"RLWG_DISABLE_EXT": "0", "RLWG_JIT": "1", "RLWG_EXT_CACHE": str(tmp_path), "MAX_JOBS": "2"}
    first, stderr1 = probe(env, prelude=BLOCK_INSTALLED)
    second, stderr2 = probe(env, prelude=BLOCK_INSTALLED)
    assert "compiling the rlwg extension" in stderr1 and "compiling" not in stderr2
    for report in (first, second):
        assert report["info"]["dtri_counts"]["cpu"] == "jit (compiled, cpu)"
    reference, _ = probe({"RLWG_DISABLE_EXT": "1"})
    assert first["counts"] == reference["counts"]
