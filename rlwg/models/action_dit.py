"""ActionDiT: the embedded action-conditioned video diffusion transformer (the default ``W_theta``).

Read top to bottom: embedders (timestep, action, 3D sin-cos positions), the attention and the
adaLN-Zero block, the final layer, the model, then the named size presets.

Conditioning follows Cosmos-Predict2's action-conditioned Video2World model:
- the context frame ``x_0`` enters by frame replacement: its latent replaces the first latent
  frame of the noisy input, it carries flow time ``t = 0``, and a mask channel marks it;
- the actions of each latent frame go through an MLP whose output is added to that frame's
  timestep embedding and, through a second projection, to every block's adaLN modulation;
- dropped actions (classifier-free guidance) use a learned null embedding instead.
Tokens are one spatial patch of one latent frame, so noise level and action stay per frame.

With ``camera_rays`` the commanded pose also reaches every token: each latent pixel's viewing ray
in camera-0 coordinates, as Pluecker coordinates ``(d, t x d)`` of the pose the actions command,
is patchified like the video and added to the patch embedding (CameraCtrl's per-pixel camera
conditioning). The projection starts at zero, so a model grown with rays computes what it computed
before until training moves it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rlwg.geometry.camera import default_intrinsics, pixel_grid
from rlwg.geometry.se3 import actions_to_poses
from rlwg.models.protocols import WorldModelModule

ATTENTION_AXES = {"factorised": ("space", "time"), "full": ("all",)}
PARAMETRISATIONS = ("velocity", "context_edm", "context_x")
# Constructor options that only add zero-initialised modules: exported weights without them load into a
# model built with them and compute the same function (rlwg.models.load_pretrained's ``grow``).
GROWABLE_OPTIONS = {"camera_rays": True}


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return torch.addcmul(shift, x, 1 + scale)  # x * (1 + scale) + shift in one pass


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """``(...,)`` -> ``(..., dim)`` cos/sin features at geometrically spaced frequencies."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[..., None] * freqs  # (..., half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)  # (..., dim)


def sincos_position_3d(frames: int, rows: int, cols: int, dim: int, device=None) -> torch.Tensor:
    """Fixed 3D positions ``(T', rows * cols, dim)``: a third of the channels per axis (t, y, x)."""
    axis_dim = 2 * (dim // 6)
    t = sinusoidal_embedding(torch.arange(frames, device=device), axis_dim)  # (T', a)
    y = sinusoidal_embedding(torch.arange(rows, device=device), axis_dim)  # (rows, a)
    x = sinusoidal_embedding(torch.arange(cols, device=device), axis_dim)  # (cols, a)
    grid = torch.cat(
        [
            t[:, None, None].expand(frames, rows, cols, axis_dim),
            y[None, :, None].expand(frames, rows, cols, axis_dim),
            x[None, None, :].expand(frames, rows, cols, axis_dim),
        ],
        dim=-1,
    )  # (T', rows, cols, 3a)
    grid = F.pad(grid, (0, dim - 3 * axis_dim))  # (T', rows, cols, dim)
    return grid.reshape(frames, rows * cols, dim)  # (T', N, dim)


class TimestepEmbedder(nn.Module):
    """Per-frame flow time ``t`` in [0, 1] -> ``(B, T', D)``; scaled by 1000 as in DiT's integer steps."""

    def __init__(self, dim: int, frequency_dim: int = 256):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, sigma: torch.Tensor) -> torch.Tensor:
        freq = sinusoidal_embedding(sigma * 1000.0, self.frequency_dim)  # (B, T', F)
        return self.mlp(freq.to(self.mlp[0].weight.dtype))  # (B, T', D)


class ActionEmbedder(nn.Module):
    """Actions ``(B, T-1, 6)`` -> per-latent-frame embedding ``(B, T', D)`` and modulation ``(B, T', M)``.

    Latent frame 0 is the context (pose ``T_00 = I``, the zero action); each later latent frame
    covers ``frames_per_latent`` pixel frames, whose actions are concatenated.
    """

    def __init__(self, dim: int, modulation_dim: int, action_dim: int = 6, frames_per_latent: int = 1):
        super().__init__()
        self.action_dim = action_dim
        self.frames_per_latent = frames_per_latent
        in_dim = action_dim * frames_per_latent
        self.mlp = nn.Sequential(nn.Linear(in_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.null = nn.Parameter(torch.zeros(dim))
        self.to_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, modulation_dim))

    def forward(
        self, actions: torch.Tensor, latent_frames: int, action_mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B = actions.shape[0]
        r = self.frames_per_latent
        per_frame = actions.reshape(B, latent_frames - 1, r * self.action_dim)  # (B, T'-1, 6r)
        context = per_frame.new_zeros(B, 1, r * self.action_dim)  # (B, 1, 6r)
        a = torch.cat([context, per_frame], dim=1).to(self.mlp[0].weight.dtype)  # (B, T', 6r)
        emb = self.mlp(a)  # (B, T', D)
        if action_mask is not None:
            emb = torch.where(action_mask[:, None, None], emb, self.null.to(emb.dtype))  # (B, T', D)
        return emb, self.to_modulation(emb)  # (B, T', D), (B, T', M)


def pluecker_rays(actions: torch.Tensor, latent_frames: int, h: int, w: int, hfov_deg: float) -> torch.Tensor:
    """Per-pixel viewing rays of the commanded poses as Pluecker coordinates ``(B, 6, T', h, w)``.

    Latent frame 0 is the context (identity pose); latent frame ``i`` takes the pose of its last pixel
    frame, action ``i r - 1`` for ``r = (T - 1) / (T' - 1)`` pixel frames per latent frame. A pixel's
    ray through a pinhole of horizontal field of view ``hfov_deg`` (``default_intrinsics``) has unit
    direction ``d = R_t K^-1 (u, v, 1)`` in camera-0 coordinates and moment ``m = t_t x d``, the same
    for every point on the ray (``X x d = m`` for ``X = t_t + s d``).
    """
    B, n = actions.shape[:2]
    r = n // (latent_frames - 1)
    R, t = actions_to_poses(actions.float()[:, r - 1 :: r])  # (B, T'-1, 3, 3), (B, T'-1, 3)
    eye = torch.eye(3, device=actions.device).expand(B, 1, 3, 3)
    R = torch.cat([eye, R], dim=1)  # (B, T', 3, 3)
    t = torch.cat([t.new_zeros(B, 1, 3), t], dim=1)  # (B, T', 3)
    K = default_intrinsics(h, w, hfov_deg).to(actions.device)
    u, v = pixel_grid(h, w, device=actions.device)  # (h, w)
    d_cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], dim=-1)
    d_cam = F.normalize(d_cam.reshape(h * w, 3), dim=-1)  # (hw, 3)
    d = torch.einsum("btij,nj->btni", R, d_cam)  # (B, T', hw, 3)
    m = torch.cross(t[:, :, None].expand_as(d), d, dim=-1)  # (B, T', hw, 3)
    rays = torch.cat([d, m], dim=-1)  # (B, T', hw, 6)
    return rays.permute(0, 3, 1, 2).reshape(B, 6, latent_frames, h, w)  # (B, 6, T', h, w)


class Attention(nn.Module):
    """Multi-head SDPA attention."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        qkv = self.qkv(x).reshape(B, L, 3, self.heads, D // self.heads)  # (B, L, 3, h, d)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x (B, h, L, d)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, h, L, d)
        return self.proj(out.transpose(1, 2).reshape(B, L, D))  # (B, L, D)


class ActionDiTBlock(nn.Module):
    """adaLN-Zero block: one attention per axis (space, time, or all tokens), then an MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, axes: tuple[str, ...], adaln_rank: int):
        super().__init__()
        self.axes = axes
        self.norms = nn.ModuleList(nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6) for _ in axes)
        self.attns = nn.ModuleList(Attention(dim, heads) for _ in axes)
        self.norm_mlp = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.modulation_dim = 3 * (len(axes) + 1) * dim
        # Low-rank adaLN as Cosmos-Predict2's adaLN-LoRA: a full (D, 9D) projection per block would
        # hold most of a small model's parameters.
        self.adaLN_modulation = nn.Sequential(
            nn.SiLU(), nn.Linear(dim, adaln_rank, bias=False), nn.Linear(adaln_rank, self.modulation_dim)
        )

    def forward(self, x: torch.Tensor, c: torch.Tensor, action_modulation: torch.Tensor) -> torch.Tensor:
        B, Tl, N, D = x.shape
        mod = self.adaLN_modulation(c) + action_modulation  # (B, T', M)
        chunks = mod[:, :, None].chunk(3 * (len(self.axes) + 1), dim=-1)  # each (B, T', 1, D)
        for i, (axis, norm, attn) in enumerate(zip(self.axes, self.norms, self.attns)):
            shift, scale, gate = chunks[3 * i : 3 * i + 3]
            h = modulate(norm(x), shift, scale)  # (B, T', N, D)
            if axis == "space":
                out = attn(h.reshape(B * Tl, N, D)).reshape(B, Tl, N, D)  # (B, T', N, D)
            elif axis == "time":
                h = h.transpose(1, 2).reshape(B * N, Tl, D)  # (B*N, T', D)
                out = attn(h).reshape(B, N, Tl, D).transpose(1, 2)  # (B, T', N, D)
            else:
                out = attn(h.reshape(B, Tl * N, D)).reshape(B, Tl, N, D)  # (B, T', N, D)
            x = torch.addcmul(x, gate, out)  # (B, T', N, D)
        shift, scale, gate = chunks[-3:]
        return torch.addcmul(x, gate, self.mlp(modulate(self.norm_mlp(x), shift, scale)))  # (B, T', N, D)


class FinalLayer(nn.Module):
    def __init__(self, dim: int, patch_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.linear = nn.Linear(dim, patch_dim)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c)[:, :, None].chunk(2, dim=-1)  # 2 x (B, T', 1, D)
        return self.linear(modulate(self.norm(x), shift, scale))  # (B, T', N, p*p*C)


class ActionDiT(WorldModelModule):
    """Velocity-predicting spatio-temporal DiT over latent videos ``(B, C, T', h, w)``.

    ``spatial_compression`` and ``temporal_compression`` describe the autoencoder whose latents the
    model works on (1 and 1 for ``PixelAutoencoder``); they fix ``latent_shape`` and how many
    actions share one latent frame.

    ``parametrisation`` says what the network's raw output ``F`` means; the model always returns a
    velocity, so samplers and losses are unaffected:

    - ``"velocity"``: ``v = F`` (plain rectified-flow velocity prediction).
    - ``"context_edm"``: EDM preconditioning around the context frame. Each generated frame is
      modelled as ``x0 = c + r`` with ``c`` the clean context latent and a residual ``r`` of std
      ``residual_std``; ``y = x_t - (1 - t) c = (1 - t) r + t eps`` then gives the linear estimate
      ``x0_skip = c + k y`` with ``k = (1 - t) s^2 / ((1 - t)^2 s^2 + t^2)``, whose error has std
      ``c_out = s t / sqrt((1 - t)^2 s^2 + t^2)``. The network predicts the normalised rest:
      ``x0_hat = x0_skip + c_out F`` and ``v = (x_t - x0_hat) / t``. At ``F = 0`` the model
      already samples "copy x_0" at high noise and keeps ``x_t`` at low noise, so a small patch
      embedding does not have to carry every pixel of the context through the transformer. With
      the SFT loss's EDM weighting at ``sigma_data = residual_std``, the velocity loss equals
      ``||F - F_target||^2`` with a unit-variance target.
    - ``"context_x"``: x-prediction around the context frame, ``x0_hat = c + residual_std F`` and
      ``v = (x_t - x0_hat) / t``. The network always outputs a clean residual, never noise: at low noise
      ``context_edm`` asks ``F`` to cancel the noise that its skip ``k y`` carries, pixel by pixel,
      through tokens of ``dim`` values per ``patch_size^2`` pixels; x-prediction asks only for the
      image (Li & He 2025, "Back to Basics: Let Denoising Generative Models Denoise"). At ``F = 0`` it
      samples the context frame. Under the SFT loss the error of ``F`` is weighted by
      ``w_edm(t) residual_std^2 / t^2``.
    """

    def __init__(
        self,
        latent_channels: int = 3,
        patch_size: int = 8,
        dim: int = 256,
        depth: int = 6,
        heads: int = 4,
        mlp_ratio: float = 4.0,
        attention: str = "factorised",
        adaln_rank: int = 64,
        action_dim: int = 6,
        spatial_compression: int = 1,
        temporal_compression: int = 1,
        parametrisation: str = "velocity",
        residual_std: float = 0.5,
        camera_rays: bool = False,
        ray_hfov_deg: float = 70.0,
    ):
        super().__init__()
        # The constructor arguments, so that exported weights can rebuild the model (pretrained.py).
        self.config = dict(
            latent_channels=latent_channels, patch_size=patch_size, dim=dim, depth=depth, heads=heads,
            mlp_ratio=mlp_ratio, attention=attention, adaln_rank=adaln_rank, action_dim=action_dim,
            spatial_compression=spatial_compression, temporal_compression=temporal_compression,
            parametrisation=parametrisation, residual_std=residual_std, camera_rays=camera_rays,
            ray_hfov_deg=ray_hfov_deg,
        )  # fmt: skip
        if attention not in ATTENTION_AXES:
            raise ValueError(f"attention must be one of {sorted(ATTENTION_AXES)}, got {attention!r}")
        if parametrisation not in PARAMETRISATIONS:
            raise ValueError(f"parametrisation must be one of {PARAMETRISATIONS}, got {parametrisation!r}")
        if not residual_std > 0:
            raise ValueError(f"residual_std must be > 0, got {residual_std}")
        if not isinstance(camera_rays, bool):
            raise ValueError(f"camera_rays must be true or false, got {camera_rays!r}")
        if not 0 < ray_hfov_deg < 180:
            raise ValueError(f"ray_hfov_deg must be > 0 and < 180 (degrees), got {ray_hfov_deg}")
        self.camera_rays = camera_rays
        self.ray_hfov_deg = float(ray_hfov_deg)
        self.parametrisation = parametrisation
        self.residual_std = float(residual_std)
        self.latent_channels = latent_channels
        self.patch_size = patch_size
        self.dim = dim
        self.action_dim = action_dim
        self.spatial_compression = spatial_compression
        self.temporal_compression = temporal_compression
        axes = ATTENTION_AXES[attention]
        # +1 input channel: the frame-replacement mask (1 on context frames), as Cosmos' condition mask.
        self.patch_embed = nn.Linear((latent_channels + 1) * patch_size**2, dim)
        # 6 Pluecker channels per latent pixel, patchified like the video
        self.ray_embed = nn.Linear(6 * patch_size**2, dim) if camera_rays else None
        self.t_embedder = TimestepEmbedder(dim)
        self.blocks = nn.ModuleList(
            ActionDiTBlock(dim, heads, mlp_ratio, axes, adaln_rank) for _ in range(depth)
        )
        self.action_embedder = ActionEmbedder(
            dim, self.blocks[0].modulation_dim, action_dim, frames_per_latent=temporal_compression
        )
        self.final_layer = FinalLayer(dim, patch_size**2 * latent_channels)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT's init; every residual branch, the action modulation, the ray embedding and the output
        start at zero.

        With adaLN-Zero each block starts as the identity and the model predicts v = 0, so training
        begins from a stable function and the action pathway grows from nothing.
        """
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        for mlp in (self.t_embedder.mlp, self.action_embedder.mlp):
            nn.init.normal_(mlp[0].weight, std=0.02)
            nn.init.normal_(mlp[2].weight, std=0.02)
        zero = [block.adaLN_modulation[-1] for block in self.blocks]
        zero += [self.final_layer.adaLN_modulation[-1], self.final_layer.linear]
        zero += [self.action_embedder.to_modulation[-1]]
        zero += [self.ray_embed] if self.ray_embed is not None else []
        for linear in zero:
            nn.init.zeros_(linear.weight)
            nn.init.zeros_(linear.bias)

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]:
        s, r = self.spatial_compression, self.temporal_compression
        if (T - 1) % r or H % s or W % s:
            raise ValueError(
                f"video (T={T}, H={H}, W={W}) does not fit the autoencoder's compression "
                f"(temporal {r}: T - 1 must be divisible; spatial {s}: H and W must be divisible)"
            )
        h, w = H // s, W // s
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"latent size {h}x{w} is not divisible by patch_size {self.patch_size}")
        return (self.latent_channels, 1 + (T - 1) // r, h, w)

    def trainable_modules(self) -> list[nn.Module]:
        # Full SFT (paper appendix): every parameter of the backbone trains.
        return [self]

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        B, C, Tl, h, w = x.shape
        p = self.patch_size
        x = x.reshape(B, C, Tl, h // p, p, w // p, p)  # (B, C, T', h/p, p, w/p, p)
        return x.permute(0, 2, 3, 5, 1, 4, 6).reshape(
            B, Tl, (h // p) * (w // p), C * p * p
        )  # (B, T', N, Cpp)

    def unpatchify(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        B, Tl, _, _ = x.shape
        p, C = self.patch_size, self.latent_channels
        x = x.reshape(B, Tl, h // p, w // p, C, p, p)  # (B, T', h/p, w/p, C, p, p)
        return x.permute(0, 4, 1, 2, 5, 3, 6).reshape(B, C, Tl, h, w)  # (B, C, T', h, w)

    def _check_inputs(self, x_t, sigma, context_latent, actions, action_mask) -> None:
        if x_t.ndim == 5 and (x_t.shape[3] % self.patch_size or x_t.shape[4] % self.patch_size):
            h, w = x_t.shape[3:]
            raise ValueError(f"latent size {h}x{w} is not divisible by patch_size {self.patch_size}")
        B, Tl = x_t.shape[0], x_t.shape[2] if x_t.ndim == 5 else 0
        self._check_shapes(
            x_t, sigma, context_latent, actions, num_actions=(Tl - 1) * self.temporal_compression
        )
        if action_mask is not None and (action_mask.shape != (B,) or action_mask.dtype != torch.bool):
            raise ValueError(
                f"action_mask must be a bool tensor of shape ({B},), "
                f"got {action_mask.dtype} {tuple(action_mask.shape)}"
            )

    def velocity(
        self, x_t: Tensor, sigma: Tensor, context_latent: Tensor, actions: Tensor, action_mask: Tensor | None
    ) -> Tensor:
        B, C, Tl, h, w = x_t.shape
        p = self.patch_size
        x = torch.cat([context_latent.to(x_t.dtype), x_t[:, :, 1:]], dim=2)  # (B, C, T', h, w)
        mask = torch.zeros_like(x[:, :1])  # (B, 1, T', h, w)
        mask[:, :, 0] = 1.0
        x = torch.cat([x, mask], dim=1)  # (B, C+1, T', h, w)
        tokens = self.patch_embed(self.patchify(x).to(self.patch_embed.weight.dtype))  # (B, T', N, D)
        pos = sincos_position_3d(Tl, h // p, w // p, self.dim, device=x.device)  # (T', N, D)
        tokens = tokens + pos.to(tokens.dtype)  # (B, T', N, D)
        if self.ray_embed is not None:
            rays = pluecker_rays(actions, Tl, h, w, self.ray_hfov_deg)  # (B, 6, T', h, w)
            ray_tokens = self.ray_embed(self.patchify(rays).to(tokens.dtype))  # (B, T', N, D)
            if action_mask is not None:  # dropped actions drop their rays too
                ray_tokens = ray_tokens * action_mask[:, None, None, None].to(tokens.dtype)
            tokens = tokens + ray_tokens  # (B, T', N, D)
        a, a_mod = self.action_embedder(actions, Tl, action_mask)  # (B, T', D), (B, T', M)
        c = self.t_embedder(sigma) + a  # (B, T', D)
        for block in self.blocks:
            tokens = block(tokens, c, a_mod)  # (B, T', N, D)
        out = self.unpatchify(self.final_layer(tokens, c), h, w)  # (B, C, T', h, w)
        if self.parametrisation == "context_edm":
            out = self._context_edm_velocity(out, x_t, sigma, context_latent)
        elif self.parametrisation == "context_x":
            c = context_latent.float()[:, :, :1]  # (B, C, 1, h, w)
            out = self._velocity_of(c + self.residual_std * out.float(), x_t, sigma)
        return out.to(x_t.dtype)  # (B, C, T', h, w)

    def _context_edm_velocity(
        self, F_out: torch.Tensor, x_t: torch.Tensor, sigma: torch.Tensor, context: torch.Tensor
    ) -> torch.Tensor:
        """Raw output ``F (B, C, T', h, w)`` -> velocity under the ``context_edm`` preconditioning (fp32).

        Frames at ``t = 0`` (the clean context) get ``v = 0``: their velocity is never used.
        """
        t = sigma.float()[:, None, :, None, None]  # (B, 1, T', 1, 1)
        s2 = self.residual_std**2
        denom = (1 - t).square() * s2 + t.square()  # (B, 1, T', 1, 1)
        k = (1 - t) * s2 / denom
        c_out = self.residual_std * t / denom.sqrt()
        c = context.float()[:, :, :1]  # (B, C, 1, h, w), broadcast over frames
        x = x_t.float()
        x0_hat = c + k * (x - (1 - t) * c) + c_out * F_out.float()  # (B, C, T', h, w)
        return self._velocity_of(x0_hat, x_t, sigma)

    @staticmethod
    def _velocity_of(x0_hat: torch.Tensor, x_t: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """The velocity ``(x_t - x0_hat) / t`` of a clean estimate ``(B, C, T', h, w)``, fp32; 0 at t = 0."""
        t = sigma.float()[:, None, :, None, None]  # (B, 1, T', 1, 1)
        positive = t > 0
        v = (x_t.float() - x0_hat) / torch.where(positive, t, torch.ones_like(t))
        return torch.where(positive, v, torch.zeros_like(v))  # (B, C, T', h, w)


def ActionDiT_CPU(**overrides) -> ActionDiT:
    """About 4.9M parameters: one forward of 4 rollouts at 64x64x13 takes about 0.17 s on 2 CPU cores."""
    return ActionDiT(**{"patch_size": 8, "dim": 192, "depth": 6, "heads": 3, **overrides})


def ActionDiT_S(**overrides) -> ActionDiT:
    return ActionDiT(**{"patch_size": 4, "dim": 384, "depth": 12, "heads": 6, **overrides})


def ActionDiT_B(**overrides) -> ActionDiT:
    return ActionDiT(**{"patch_size": 4, "dim": 768, "depth": 12, "heads": 12, **overrides})


ACTIONDIT_PRESETS = {"ActionDiT_CPU": ActionDiT_CPU, "ActionDiT_S": ActionDiT_S, "ActionDiT_B": ActionDiT_B}
