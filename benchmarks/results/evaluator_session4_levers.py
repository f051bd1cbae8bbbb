"""Session 4: weight-free refinement levers of TinyGeometryNet (benchmarks/results/evaluators.md).

The net runs once on the first N fresh ``eval`` clips of a regime; each variant re-runs only the
refinement (``rlwg.evaluators.refine``, its module constants patched for the measurement), then the
diagnostics: refinement with the true depth and with the net's depth divided by its per-clip oracle
scale. Not a test and not part of the package (the lead decides what changes in rlwg/evaluators).

    python benchmarks/results/evaluator_session4_levers.py rlwg/weights/tiny_geometry seen 16 ["NAME|NAME"]
"""

import json
import sys
import time
from pathlib import Path

import torch

import rlwg.evaluators.refine as rf
from rlwg.evaluator_report import load_clips
from rlwg.evaluators.corruptions import gaussian_blur
from rlwg.evaluators.protocols import GeometryEstimate
from rlwg.evaluators.tiny_geometry import load_pretrained, photometric_consistency
from rlwg.geometry import consecutive_relative_poses
from rlwg.metrics.functional.geometry_accuracy import geometry_errors, summarize

torch.set_num_threads(1)
ORIG_RC = rf.refine_consecutive


def make_rc(sigmas, radii=None, damping=1e-3):
    def rc(video, depth, R_rel, t_rel, K, iters=(8, 8)):
        B, T, _, H, W = video.shape
        gray = video.float().mean(2)
        src_depth = depth[:, :-1].reshape(-1, H, W).float()
        R, t = R_rel.reshape(-1, 3, 3).float(), t_rel.reshape(-1, 3).float()
        for stage, (sigma, n) in enumerate(zip(sigmas, iters)):
            r = radii[stage] if radii else max(1, int(round(2.7 * sigma)))
            blurred = gray if sigma == 0 else gaussian_blur(gray[:, :, None], sigma, radius=r)[:, :, 0]
            src, dst = blurred[:, :-1].reshape(-1, H, W), blurred[:, 1:].reshape(-1, H, W)
            R, t = rf.align_pair(src, dst, src_depth, K.float(), R, t, iters=n, damping=damping)
        return R.view(B, T - 1, 3, 3), t.view(B, T - 1, 3)

    return rc


def estimate(net, frames, out, iters, rc=None, depth_override=None, rescale=True):
    R, t, log_depth, valid_logit = out
    depth = torch.where(valid_logit > 0, log_depth.exp(), torch.full_like(log_depth, float("inf")))
    if depth_override is not None:
        depth = depth_override
    rf.refine_consecutive = rc or ORIG_RC
    orig_ratio = rf.depth_ratio
    if not rescale:
        rf.depth_ratio = lambda a, b, R, t, K: torch.ones(a.shape[0])
    try:
        K = net.K_net
        if iters:
            R_rel, t_rel = consecutive_relative_poses(R, t)
            R_rel, t_rel, depth = rf.refine_clip(frames, depth, R_rel, t_rel, K, tuple(iters))
            R, t = rf.chain(R_rel, t_rel)
        ratio, contrast = photometric_consistency(frames, depth, R, t, K)
    finally:
        rf.refine_consecutive = ORIG_RC
        rf.depth_ratio = orig_ratio
    B, T = frames.shape[:2]
    valid = (ratio < 0.6) & (contrast > 0.01)
    return GeometryEstimate(
        R=R, t=t, depth=depth, K=K.expand(B, T, 3, 3).clone(), metric_scale=None, valid=valid
    )


def _line(s: dict) -> str:
    keys = ("rot_err_last_deg", "trans_err_last_frac", "depth_absrel", "dtri_self")
    return " ".join(f"{k.split('_')[0]} {s[k]:.4f}" for k in keys)


VARIANTS = {
    "default (8,8) s1.5/0.7": dict(iters=(8, 8)),
    "(4,4)": dict(iters=(4, 4)),
    "(12,12)": dict(iters=(12, 12)),
    "(16,16)": dict(iters=(16, 16)),
    "(16,8)": dict(iters=(16, 8)),
    "(8,16)": dict(iters=(8, 16)),
    "3 stages s2.5/1.5/0.7 (8,8,8)": dict(iters=(8, 8, 8), rc=make_rc((2.5, 1.5, 0.7), (6, 4, 3))),
    "3 stages s1.5/0.7/0 (8,8,4)": dict(iters=(8, 8, 4), rc=make_rc((1.5, 0.7, 0.0), (4, 3, 0))),
    "3 stages s1.5/0.7/0.4 (8,8,8)": dict(iters=(8, 8, 8), rc=make_rc((1.5, 0.7, 0.4), (4, 3, 2))),
    "damping 1e-2": dict(iters=(8, 8), rc=make_rc((1.5, 0.7), (4, 3), 1e-2)),
    "damping 1e-4": dict(iters=(8, 8), rc=make_rc((1.5, 0.7), (4, 3), 1e-4)),
    "no depth rescale": dict(iters=(8, 8), rescale=False),
    "network only": dict(iters=()),
}

if __name__ == "__main__":
    weights, regime, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    names = sys.argv[4].split("|") if len(sys.argv) > 4 and sys.argv[4] else list(VARIANTS)
    d = Path(weights)
    net = load_pretrained(d.name, directory=d.parent)
    b = load_clips(regime, n, "cpu")
    frames = b["frames"].float().clamp(0, 1)
    t0 = time.time()
    with torch.no_grad():
        out = net.forward(frames)
    t_net = time.time() - t0
    print(f"net forward {t_net:.1f} s", flush=True)
    res = {}
    with torch.no_grad():
        for name in names:
            t0 = time.time()
            est = estimate(net, frames, out, **VARIANTS[name])
            dt = time.time() - t0
            s = summarize(geometry_errors(est, b))
            s["sec"] = dt + t_net
            res[name] = s
            print(f"{regime} {name:34s} {_line(s)} valid {s['valid']:.3f} sec {s['sec']:.1f}", flush=True)
        # diagnostics: per-clip scale of the network depth; refinement with true / oracle-scaled depth
        R, t, log_depth, valid_logit = out
        dep = torch.where(valid_logit > 0, log_depth.exp(), torch.full_like(log_depth, float("inf")))
        gt = b["depth"].float()
        ok = gt.isfinite() & (gt > 0) & dep.isfinite()
        ratios = []
        for i in range(n):
            ratios.append(float((dep[i][ok[i]] / gt[i][ok[i]]).median()))
        ratios = torch.tensor(ratios)
        scaled = dep / ratios[:, None, None, None]
        diag = {}
        for name, dov in (
            ("true depth", torch.where(gt.isfinite() & (gt > 0), gt, torch.full_like(gt, float("inf")))),
            ("net depth / oracle clip scale", scaled),
        ):
            est = estimate(net, frames, out, (8, 8), depth_override=dov)
            s = summarize(geometry_errors(est, b))
            diag[name] = s
            print(f"{regime} DIAG refine with {name:30s} {_line(s)}", flush=True)
        # scale-invariant absrel of the network depth (per-clip oracle scale), and the ratio spread
        rel = torch.where(ok, (scaled - gt).abs() / gt.clamp_min(1e-6), torch.zeros_like(gt))
        si = float((rel.sum((1, 2, 3)) / ok.sum((1, 2, 3))).mean())
        diag["clip_scale_ratio"] = {
            "min": float(ratios.min()),
            "max": float(ratios.max()),
            "median_abs_log": float(ratios.log().abs().median()),
            "mean_abs_dev": float((ratios - 1).abs().mean()),
        }
        diag["net_absrel_after_oracle_clip_scale"] = si
        print(f"{regime} clip scale ratio {diag['clip_scale_ratio']}; net absrel, oracle scale {si:.4f}")
    print(json.dumps({"variants": res, "diag": diag}))
