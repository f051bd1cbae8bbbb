"""TinyGeometryNet: the embedded feed-forward 3D evaluator (paper 3.1, in the spirit of VGGT / MapAnything).

A shared per-frame CNN encoder turns each 64 x 64 frame into an 8 x 8 grid of tokens plus one camera
token; a transformer alternates attention within each frame and across all frames (frame 0 carries a
reference embedding, so every pose is read relative to it); the camera tokens regress each frame's
pose ``T_0t`` (6D rotation + metric translation) and a U-Net decoder over the tokens and the encoder's
skip features regresses log z-depth at input resolution and a
validity logit per pixel (sky and other pixels without depth get ``inf``, invalid by docs/conventions.md).
At evaluation the regressed geometry is refined without weights (``rlwg.evaluators.refine``): each
consecutive relative pose by direct photometric alignment with the predicted depth, and each depth map
rescaled to agree with the previous one; poses relative to frame 0 are chained from the refined
relative poses. Intrinsics are not estimated: the net reads
videos of the synthetic world's pinhole camera (``hfov_deg``), so ``K`` is that camera's.

``valid`` (see :func:`photometric_consistency`): a clip is readable when the net's own depth and
poses explain it, i.e. warping each frame into the next with them leaves a photometric residual well
below that of unrelated pixels. Pure noise (nothing to explain) and flat frames give ``valid=False``.

Weights travel as an export, ``NAME.safetensors`` (fp16) + ``NAME.json`` (config, provenance):
:func:`save_pretrained` writes one, :func:`load_pretrained` reads it as the frozen evaluator, and
:func:`load_init_weights` as the trainable net a training run continues from.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.profiler import record_function

from rlwg.evaluators.protocols import GeometryEstimate, check_video
from rlwg.evaluators.refine import align_pair, chain, refine_clip
from rlwg.geometry import backproject, consecutive_relative_poses, default_intrinsics, project
from rlwg.options import Options, check_choice

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


@dataclass(frozen=True)
class TinyGeometryConfig:
    dim: int = 192
    depth: int = 6  # transformer blocks, alternating frame / global attention
    heads: int = 6
    widths: tuple[int, int, int] = (32, 64, 96)  # encoder channels at 1, 1/2 and 1/4 resolution
    image_size: int = 64
    hfov_deg: float = 70.0
    log_depth_bias: float = math.log(6.0)  # typical depth of the synthetic world, metres
    refine_iters: tuple[int, ...] = (8, 8)  # Gauss-Newton iterations per stage of refine_clip; () = off
    valid_ratio: float = 0.6  # photometric_consistency threshold for valid=True
    valid_min_contrast: float = 0.01  # mean |I - unrelated I| below this: a flat video, nothing to read


@dataclass(frozen=True)
class InferenceOptions(Options):
    """How a frozen :class:`TinyGeometryNet` runs its ``__call__`` (set with ``configure_inference``).

    precision: the network trunk's arithmetic: ``"ambient"`` follows the caller's autocast (bf16 inside a
        ``bf16-mixed`` trainer, fp32 elsewhere), ``"fp32"`` or ``"bf16"`` force it. The pose and depth heads,
        the refinement and the consistency check are fp32 in every case.
    channels_last: the convolutions read and write NHWC (faster on tensor cores).
    compile_net / compile_refine: ``torch.compile`` the network's forward / the pose refinement's
        Gauss-Newton stage (``rlwg.evaluators.refine.align_pair``).
    parallel_pairs: refine all consecutive pairs of a clip at once and chain the depth scales after
        (``rlwg.evaluators.refine.refine_clip``'s ``parallel``): a twelfth of the refinement's launches,
        readings slightly different from the sequential refinement's.
    cuda_graph: on a CUDA device, capture everything after the network (the refinement, the chaining and
        the consistency check: thousands of small kernels) as one CUDA graph per input shape and replay
        it, the same kernels with one launch. Ignored on other devices; where capture fails the call
        runs eagerly and warns once.
    """

    precision: str = "ambient"
    channels_last: bool = False
    compile_net: bool = False
    compile_refine: bool = False
    parallel_pairs: bool = False
    cuda_graph: bool = False

    def problems(self) -> dict[str, str | None]:
        def flag(name: str) -> str | None:
            value = getattr(self, name)
            return None if isinstance(value, bool) else f"must be True or False, got {value!r}"

        return {
            **super().problems(),
            "precision": check_choice(self.precision, ("ambient", "fp32", "bf16")),
            **{
                name: flag(name)
                for name in ("channels_last", "compile_net", "compile_refine", "parallel_pairs", "cuda_graph")
            },
        }


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """Gram-Schmidt of two predicted columns (Zhou et al. 2019): ``(..., 6) -> (..., 3, 3)``."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)  # columns b1, b2, b3


def _conv_block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1),
        nn.GroupNorm(8, c_out),
        nn.GELU(),
        nn.Conv2d(c_out, c_out, 3, 1, 1),
        nn.GroupNorm(8, c_out),
        nn.GELU(),
    )


class FrameEncoder(nn.Module):
    """Per-frame CNN: ``(N, 3, S, S)`` -> skips at 1, 1/2, 1/4 and tokens ``(N, (S/8)^2, dim)``."""

    def __init__(self, widths: tuple[int, int, int], dim: int):
        super().__init__()
        w1, w2, w3 = widths
        self.s1 = _conv_block(3, w1)
        self.s2 = _conv_block(w1, w2, stride=2)
        self.s3 = _conv_block(w2, w3, stride=2)
        self.s4 = nn.Conv2d(w3, dim, 3, 2, 1)

    def forward(self, x: Tensor) -> tuple[list[Tensor], Tensor]:
        f1 = self.s1(x)  # (N, w1, S, S)
        f2 = self.s2(f1)  # (N, w2, S/2, S/2)
        f3 = self.s3(f2)  # (N, w3, S/4, S/4)
        tokens = self.s4(f3).flatten(2).transpose(1, 2)  # (N, (S/8)^2, dim)
        return [f1, f2, f3], tokens


class Block(nn.Module):
    """Pre-LN transformer block; attention runs over dimension 1 of whatever grouping it is given."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: Tensor) -> Tensor:
        G, L, D = x.shape
        qkv = self.qkv(self.norm1(x)).view(G, L, 3, self.heads, D // self.heads)  # (G, L, 3, h, D/h)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (G, h, L, D/h)
        a = F.scaled_dot_product_attention(q, k, v)  # (G, h, L, D/h)
        x = x + self.proj(a.transpose(1, 2).reshape(G, L, D))  # (G, L, D)
        return x + self.mlp(self.norm2(x))  # (G, L, D)


class DepthDecoder(nn.Module):
    """U-Net decoder: tokens at 1/8 plus encoder skips -> log-depth and validity logit ``(N, 2, S, S)``."""

    def __init__(self, widths: tuple[int, int, int], dim: int):
        super().__init__()
        w1, w2, w3 = widths
        self.inp = nn.Conv2d(dim, w3, 1)
        self.u3 = _conv_block(2 * w3, w3)
        self.u2 = _conv_block(w3 + w2, w2)
        self.u1 = _conv_block(w2 + w1, w1)
        self.out = nn.Conv2d(w1, 2, 3, 1, 1)  # log-depth, validity logit

    def forward(self, grid: Tensor, skips: list[Tensor]) -> Tensor:
        f1, f2, f3 = skips
        x = F.interpolate(self.inp(grid), scale_factor=2, mode="bilinear")  # (N, w3, S/4, S/4)
        x = self.u3(torch.cat([x, f3], 1))  # (N, w3, S/4, S/4)
        x = F.interpolate(x, scale_factor=2, mode="bilinear")  # (N, w3, S/2, S/2)
        x = self.u2(torch.cat([x, f2], 1))  # (N, w2, S/2, S/2)
        x = F.interpolate(x, scale_factor=2, mode="bilinear")  # (N, w2, S, S)
        x = self.u1(torch.cat([x, f1], 1))  # (N, w1, S, S)
        with torch.autocast(x.device.type, enabled=False):  # bf16 would quantise log-depth to ~1%
            return self.out(x.float())  # (N, 2, S, S)


class TinyGeometryNet(nn.Module):
    """Embedded 3D evaluator: ``video (B, T, 3, H, W)`` -> poses relative to frame 0, depth, K.

    ``forward`` is the differentiable training path (raw outputs at the net's resolution);
    ``__call__`` of a frozen instance is the :class:`GeometryEvaluator` protocol: it resizes the
    video to ``image_size``, runs without gradients and adds ``K`` and the ``valid`` flag. Depth and
    ``K`` are returned at ``image_size`` (``H' = W' = image_size``); translations are metric
    (``metric_scale=None``).
    """

    def __init__(self, config: TinyGeometryConfig | None = None, **overrides):
        super().__init__()
        cfg = TinyGeometryConfig(**{**asdict(config or TinyGeometryConfig()), **overrides})
        cfg = replace(cfg, widths=tuple(cfg.widths), refine_iters=tuple(cfg.refine_iters))
        if cfg.image_size % 8 or cfg.dim % cfg.heads:
            raise ValueError(f"image_size must be a multiple of 8 and dim of heads, got {cfg}")
        self.config = cfg
        n_tokens = (cfg.image_size // 8) ** 2
        self.encoder = FrameEncoder(cfg.widths, cfg.dim)
        self.pos = nn.Parameter(torch.zeros(1, 1, n_tokens + 1, cfg.dim))
        self.camera_token = nn.Parameter(torch.zeros(1, 1, 1, cfg.dim))
        self.reference = nn.Parameter(torch.zeros(1, 2, 1, cfg.dim))  # [frame 0, other frames]
        self.blocks = nn.ModuleList([Block(cfg.dim, cfg.heads) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.dim)
        self.pose_head = nn.Sequential(nn.Linear(cfg.dim, cfg.dim), nn.GELU(), nn.Linear(cfg.dim, 9))
        self.depth_head = DepthDecoder(cfg.widths, cfg.dim)
        self.register_buffer("K_net", default_intrinsics(cfg.image_size, cfg.image_size, cfg.hfov_deg))
        self.initialize_weights()
        self.inference = InferenceOptions()
        self._compiled_net = self._compiled_align = None
        self._graphs: dict = {}  # (shape, device) -> (static inputs, static outputs, graph), or None

    def configure_inference(self, options: InferenceOptions | None = None, **fields) -> TinyGeometryNet:
        """How the frozen evaluator runs (``__call__``): see :class:`InferenceOptions`; what it computes
        is unchanged up to the precision chosen. Returns ``self``."""
        opts = InferenceOptions.coerce(options, "TinyGeometryNet", "inference")
        opts = replace(opts, **fields) if fields else opts
        if opts.channels_last != self.inference.channels_last:
            self.to(memory_format=torch.channels_last if opts.channels_last else torch.contiguous_format)
        self._compiled_net = torch.compile(self.forward, dynamic=False) if opts.compile_net else None
        self._compiled_align = torch.compile(align_pair, dynamic=False) if opts.compile_refine else None
        self._graphs = {}  # captured with the previous options' kernels
        self.inference = opts
        return self

    def initialize_weights(self) -> None:
        # Zero pose output: every frame starts at the identity pose, the right prior at frame 0 and
        # close to it for small motions; the depth bias starts at the world's typical depth.
        nn.init.trunc_normal_(self.pos, std=0.02)
        nn.init.trunc_normal_(self.camera_token, std=0.02)
        nn.init.trunc_normal_(self.reference, std=0.02)
        nn.init.zeros_(self.pose_head[-1].weight)
        nn.init.zeros_(self.pose_head[-1].bias)
        nn.init.constant_(self.depth_head.out.bias, self.config.log_depth_bias)
        nn.init.constant_(self.depth_head.out.bias[1:], 2.0)  # most pixels have a depth

    def forward(self, video: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``video (B, T, 3, S, S)`` in [0, 1] -> ``R (B, T, 3, 3), t (B, T, 3)``, ``log_depth`` and
        ``valid_logit``, each ``(B, T, S, S)``."""
        B, T, _, S, _ = video.shape
        x = (video.flatten(0, 1) - 0.5) / 0.25  # (BT, 3, S, S)
        if self.inference.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)  # NHWC, the layout the weights were given
        skips, tokens = self.encoder(x)  # tokens (BT, n, D)
        D = tokens.shape[-1]
        tokens = tokens.view(B, T, -1, D)  # (B, T, n, D)
        cam = self.camera_token.expand(B, T, 1, D)  # (B, T, 1, D)
        ref = torch.cat(
            [self.reference[:, :1], self.reference[:, 1:].expand(1, T - 1, 1, D)], 1
        )  # (1, T, 1, D)
        h = torch.cat([cam, tokens], 2) + self.pos + ref  # (B, T, n+1, D)
        L = h.shape[2]
        for i, block in enumerate(self.blocks):
            if i % 2 == 0:
                h = block(h.view(B * T, L, D)).view(B, T, L, D)  # frame attention
            else:
                h = block(h.view(B, T * L, D)).view(B, T, L, D)  # global attention
        h = self.norm(h)  # (B, T, n+1, D)
        with torch.autocast(video.device.type, enabled=False):  # bf16 would quantise rotations to ~0.3 deg
            pose = self.pose_head(h[:, :, 0].float())  # (B, T, 9)
        eye6 = pose.new_tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        R = rotation_6d_to_matrix(pose[..., :6] + eye6)  # (B, T, 3, 3)
        t = pose[..., 6:]  # (B, T, 3)
        first = torch.arange(T, device=video.device) == 0  # frame 0 is the reference, exactly
        R = torch.where(first.view(1, T, 1, 1), torch.eye(3, device=video.device), R)  # (B, T, 3, 3)
        t = torch.where(first.view(1, T, 1), torch.zeros_like(t), t)  # (B, T, 3)
        grid = h[:, :, 1:].transpose(2, 3).reshape(B * T, D, S // 8, S // 8)  # (BT, D, S/8, S/8)
        dense = self.depth_head(grid, skips).float().view(B, T, 2, S, S)  # (B, T, 2, S, S)
        return R, t, dense[:, :, 0], dense[:, :, 1]

    def _geometry(self, frames: Tensor, R: Tensor, t: Tensor, depth: Tensor) -> tuple[Tensor, ...]:
        """Everything after the network, in fp32: the refinement of the regressed poses and depth, the
        chaining to frame 0, the consistency check. -> ``R, t, depth, ratio, contrast``."""
        opts = self.inference
        if self.config.refine_iters:
            R_rel, t_rel = consecutive_relative_poses(R, t)  # (B, T-1, 3, 3), (B, T-1, 3)
            with record_function("tiny_geometry.refine"):
                R_rel, t_rel, depth = refine_clip(
                    frames, depth, R_rel, t_rel, self.K_net, self.config.refine_iters,
                    self._compiled_align or align_pair, parallel=opts.parallel_pairs,
                )  # fmt: skip
            R, t = chain(R_rel, t_rel)  # (B, T, 3, 3), (B, T, 3)
        with record_function("tiny_geometry.consistency"):
            ratio, contrast = photometric_consistency(frames, depth, R, t, self.K_net)  # (B,), (B,)
        return R, t, depth, ratio, contrast

    def _graphed_geometry(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        """:meth:`_geometry` replayed from a CUDA graph captured once per input shape (``cuda_graph``)."""
        key = (tuple(tuple(x.shape) for x in inputs), inputs[0].device)
        if key not in self._graphs:
            try:
                self._graphs[key] = _capture(self._geometry, inputs)
            except RuntimeError as err:  # an op that synchronises with the host cannot be captured
                warnings.warn(
                    f"TinyGeometryNet: cuda_graph capture failed ({str(err).splitlines()[0]}); "
                    "the geometry runs eagerly for this shape",
                    RuntimeWarning,
                    stacklevel=3,
                )
                torch.cuda.synchronize(inputs[0].device)
                self._graphs[key] = None
        entry = self._graphs[key]
        if entry is None:
            return self._geometry(*inputs)
        static, outputs, graph = entry
        for dst, src in zip(static, inputs):
            dst.copy_(src)
        graph.replay()
        return tuple(o.clone() for o in outputs)  # the next replay overwrites the static outputs

    @torch.no_grad()
    def __call__(self, video: Tensor) -> GeometryEstimate:
        if self.training:
            raise RuntimeError("TinyGeometryNet is a frozen evaluator: call .eval() first (forward() trains)")
        check_video(video, "TinyGeometryNet")
        B, T = video.shape[:2]
        S = self.config.image_size
        frames = video.to(self.K_net.device, torch.float32).clamp(0, 1)
        if frames.shape[-2:] != (S, S):
            frames = F.interpolate(frames.flatten(0, 1), size=(S, S), mode="area").view(B, T, 3, S, S)
        opts = self.inference
        if opts.precision == "ambient":
            precision = contextlib.nullcontext()  # the caller's autocast, if any
        else:
            precision = torch.autocast(frames.device.type, torch.bfloat16, enabled=opts.precision == "bf16")
        with record_function("tiny_geometry.net"), precision:
            R, t, log_depth, valid_logit = (self._compiled_net or self.forward)(frames)
        depth = torch.where(valid_logit > 0, log_depth.exp(), torch.full_like(log_depth, float("inf")))
        with torch.autocast(frames.device.type, enabled=False):  # geometry in fp32 even under AMP
            inputs = (frames, R.float(), t.float(), depth.float())
            if opts.cuda_graph and frames.is_cuda:
                R, t, depth, ratio, contrast = self._graphed_geometry(*inputs)
            else:
                R, t, depth, ratio, contrast = self._geometry(*inputs)
        K = self.K_net.expand(B, T, 3, 3)  # (B, T, 3, 3)
        valid = (ratio < self.config.valid_ratio) & (contrast > self.config.valid_min_contrast)
        return GeometryEstimate(R=R, t=t, depth=depth, K=K.clone(), metric_scale=None, valid=valid)


def _capture(fn, inputs: tuple[Tensor, ...]):
    """``fn`` captured as a CUDA graph on copies of ``inputs``: (static inputs, static outputs, graph)."""
    static = tuple(x.clone() for x in inputs)
    side = torch.cuda.Stream(device=static[0].device)
    side.wait_stream(torch.cuda.current_stream(static[0].device))
    with torch.cuda.stream(side):  # warm-up off the capturing stream (compiled kernels, allocator pools)
        for _ in range(2):
            fn(*static)
    torch.cuda.current_stream(static[0].device).wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        outputs = fn(*static)
    return static, outputs, graph


def configure_evaluator(
    evaluator, inference: dict | None, owner: str = "GRPOModule", name: str = "evaluator_inference"
) -> None:
    """Give the frozen geometry evaluator ``inference`` (``InferenceOptions`` fields: GRPOModule's
    ``evaluator_inference``, ``rlwg.evaluate``'s ``--evaluator-inference``); ``None`` leaves it as it is.
    Refused for an evaluator without ``configure_inference``; ``owner`` and ``name`` name the setting."""
    if inference is None:
        return
    if not hasattr(evaluator, "configure_inference"):
        raise ValueError(
            f"{owner}: {name} is set, but {type(evaluator).__name__} has no configure_inference: "
            "drop the option"
        )
    evaluator.configure_inference(InferenceOptions.coerce(inference, owner, name))


def photometric_consistency(
    frames: Tensor, depth: Tensor, R: Tensor, t: Tensor, K: Tensor
) -> tuple[Tensor, Tensor]:
    """How well a geometry explains a video: ``(ratio (B,), contrast (B,))``.

    For each consecutive pair, every pixel of frame ``t`` is carried into frame ``t+1`` with its depth
    and the relative pose, and the grey level found there (bilinear) is compared with its own.
    ``ratio`` is the median over pairs of that mean absolute residual divided by ``contrast``, the mean
    absolute difference to an unrelated pixel (frame ``t+1`` rolled by half the image). A correct
    geometry on a textured video gives a ratio far below 1; on noise nothing can be explained and the
    ratio stays near 1 whatever the geometry.
    """
    B, T, _, H, W = frames.shape
    gray = frames.mean(2)  # (B, T, H, W)
    R_rel, t_rel = consecutive_relative_poses(R, t)  # (B, T-1, 3, 3), (B, T-1, 3)
    X = backproject(depth[:, :-1], K)  # (B, T-1, H, W, 3)
    X = torch.einsum("btij,bthwj->bthwi", R_rel, X) + t_rel[:, :, None, None]  # (B, T-1, H, W, 3)
    uv, z = project(X, K)  # (B, T-1, H, W, 2), (B, T-1, H, W)
    grid = torch.stack([2 * uv[..., 0] / (W - 1) - 1, 2 * uv[..., 1] / (H - 1) - 1], -1)  # (B, T-1, H, W, 2)
    inside = (z > 1e-3) & (grid.abs() <= 1).all(-1) & depth[:, :-1].isfinite()  # (B, T-1, H, W)
    grid = torch.where(inside[..., None], grid, torch.zeros_like(grid)).flatten(0, 1)  # (B(T-1), H, W, 2)
    target = gray[:, 1:].flatten(0, 1)[:, None]  # (B(T-1), 1, H, W)
    warped = F.grid_sample(target, grid, mode="bilinear", align_corners=True).view(B, T - 1, H, W)
    n = inside.sum((-1, -2)).clamp_min(1)  # (B, T-1)
    residual = ((warped - gray[:, :-1]).abs() * inside).sum((-1, -2)) / n  # (B, T-1)
    unrelated = gray[:, 1:].roll((H // 2, W // 2), dims=(-2, -1))  # (B, T-1, H, W)
    contrast = (unrelated - gray[:, :-1]).abs().mean((-1, -2))  # (B, T-1)
    ratio = residual / contrast.clamp_min(1e-6)  # (B, T-1)
    ratio = torch.where(inside.flatten(2).any(-1), ratio, torch.ones_like(ratio))  # nothing overlaps: unread
    return ratio.median(1).values, contrast.mean(1)


def _read_export_json(meta_path: Path) -> dict:
    """The json of a TinyGeometryNet export; ``ValueError`` when it has no ``config``."""
    from rlwg.files import read_json

    meta = read_json(meta_path)
    if "config" not in meta:
        hint = " (world-model weights: rlwg.models.load_pretrained reads them)"
        hint = hint if "architecture" in meta else ""
        raise ValueError(f"{meta_path} has no 'config': not a TinyGeometryNet export{hint}")
    return meta


def _load_net(weights: Path, meta_path: Path, config: dict, sha256: str | None = None) -> TinyGeometryNet:
    """The fp32 net of ``config`` (the json's) with the export's weights, refused when ``sha256`` (the
    json's ``weights_sha256``) is not the weights file's."""
    from rlwg.files import load_safetensors

    net = TinyGeometryNet(**config)
    state = {k: v.float() for k, v in load_safetensors(weights, sha256=sha256, recorded_in=meta_path).items()}
    try:
        net.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"{weights} does not match the architecture in {meta_path}: {err}") from err
    return net


def load_pretrained(
    name: str = "tiny_geometry", device: torch.device | str = "cpu", directory: Path | str = WEIGHTS_DIR
) -> TinyGeometryNet:
    """The frozen evaluator from ``{directory}/{name}.safetensors`` (+ ``{name}.json``), by default the
    weights shipped in ``rlwg/weights/``."""
    weights, meta = Path(directory) / f"{name}.safetensors", Path(directory) / f"{name}.json"
    for path in (weights, meta):
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} is missing: reinstall rlwg, or train it with `python -m rlwg.fit --config "
                "evaluator` (the shipped configs/evaluator.yaml) and pass the export's folder as directory"
            )
    record = _read_export_json(meta)
    net = _load_net(weights, meta, record["config"], record.get("weights_sha256"))
    return net.eval().requires_grad_(False).to(device)


def save_pretrained(net: TinyGeometryNet, name: str, directory: Path, extra: dict | None = None) -> Path:
    """Write ``{name}.safetensors`` (fp16, to stay well under 10 MB) and ``{name}.json`` (config + extra +
    the weights' ``weights_sha256``, checked by every load)."""
    from safetensors.torch import save_file

    from rlwg.files import atomic_file, atomic_write_text, sha256_file

    directory = Path(directory)
    state = {k: v.detach().to("cpu", torch.float16).contiguous() for k, v in net.state_dict().items()}
    with atomic_file(directory / f"{name}.safetensors") as tmp:  # the weights first, then their json
        save_file(state, str(tmp))
        digest = sha256_file(tmp)
    record = {"config": asdict(net.config), **(extra or {}), "weights_sha256": digest}
    atomic_write_text(directory / f"{name}.json", json.dumps(record, indent=2))
    return directory / f"{name}.safetensors"


# the totals an export of a training run records, summed over a chain of continued runs
TOTAL_KEYS = ("trained_steps", "train_seconds", "clips_seen")


def resolve_init_weights(init_weights: str | Path) -> tuple[Path, Path]:
    """``(weights.safetensors, weights.json)`` of ``init_weights``: a bare name (no ``/``, no
    ``.safetensors``, e.g. ``"tiny_geometry"``) names weights shipped in ``rlwg/weights/``; anything
    else is a path to an exported ``.safetensors`` (or to its stem, ``DIR/tiny_geometry``), its json
    beside it. Raises ``FileNotFoundError`` naming the missing file."""
    text = str(init_weights)
    if not text:
        raise ValueError("init_weights is empty: give a shipped name or a path to a .safetensors export")
    if "/" not in text and not text.endswith(".safetensors"):
        weights = WEIGHTS_DIR / f"{text}.safetensors"
    else:
        weights = Path(text) if text.endswith(".safetensors") else Path(f"{text}.safetensors")
    meta = weights.with_suffix(".json")
    for path in (weights, meta):
        if not path.is_file():
            raise FileNotFoundError(
                f"init_weights {text!r}: {path} is missing (an export is NAME.safetensors + NAME.json, "
                "written by EvaluatorModule's export_path or rlwg.evaluators.tiny_geometry.save_pretrained)"
            )
    return weights, meta


def _config_dict(config: TinyGeometryConfig | dict) -> dict:
    """A TinyGeometryConfig (or its json) as a plain dict with tuples as lists, comparable to the json."""
    d = asdict(TinyGeometryConfig(**config)) if isinstance(config, dict) else asdict(config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def load_init_weights(init_weights: str | Path, net: dict | None = None) -> tuple[TinyGeometryNet, dict]:
    """The trainable (fp32, train mode) :class:`TinyGeometryNet` of an export, and its provenance.

    ``net`` (keyword arguments of :class:`TinyGeometryConfig`): ``None`` takes the architecture from
    the export's json; otherwise the config it builds (defaults filled in) must equal the export's, else
    ``ValueError`` naming every differing key with both values. Returns ``(net, info)`` with
    ``info = {"source", "path", "sha256", "previous": {trained_steps, train_seconds, clips_seen,
    runs}}``, ``previous`` the totals of the chain up to this export (its ``cumulative`` if it has
    one, else its own run's figures, else zeros).
    """
    weights, meta_path = resolve_init_weights(init_weights)
    meta = _read_export_json(meta_path)
    exported = _config_dict(meta["config"])
    if net is not None:
        wanted = _config_dict({k: tuple(v) if k == "widths" else v for k, v in net.items()})
        diff = {k: (wanted[k], exported.get(k)) for k in wanted if wanted[k] != exported.get(k)}
        if diff:
            raise ValueError(
                f"net config differs from the export {meta_path} in "
                + ", ".join(f"{k} (net {a!r}, export {b!r})" for k, (a, b) in diff.items())
                + ": leave `net` unset to take the export's architecture"
            )
    model = _load_net(weights, meta_path, meta["config"], meta.get("weights_sha256"))
    cumulative = meta.get("cumulative") or {}
    previous = {k: cumulative.get(k, meta.get(k, 0)) for k in TOTAL_KEYS}
    previous["runs"] = cumulative.get("runs", 1 if "trained_steps" in meta else 0)
    info = {
        "source": str(init_weights),
        "path": str(weights.resolve()),
        "sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
        "previous": previous,
    }
    return model.train().requires_grad_(True), info
