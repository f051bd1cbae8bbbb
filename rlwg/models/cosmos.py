"""Cosmos-Predict2 Video2World as an action-conditioned rlwg world model via diffusers (``rlwg[cosmos]``).

The paper post-trains Cosmos-Predict2-2B Video2World (GrndCtrl section 4 and appendix "Implementation
Details"): NVIDIA's action-conditioned variant with the action space cut from 7 to 6 DoF, "6x12 action
embeddings" initialised randomly, the Wan2.1 VAE frozen. This file wraps diffusers'
``CosmosTransformer3DModel`` and ``AutoencoderKLWan`` into rlwg's ``WorldModel`` and ``Autoencoder``.

Action conditioning (NVIDIA's ``ActionConditionedMinimalV1LVGDiT``). The 12 actions of a clip are
flattened to one ``(6 * 12,)`` vector; two GELU(tanh) MLPs map it to ``a_D (D,)`` and ``a_3D (3D,)``.
Cosmos' timestep embedder returns, per latent frame, the sinusoidal projection ``e_t (D,)`` (the
"timestep embedding", normalised by an RMSNorm before use) and the adaLN-LoRA vector ``l_t (3D,)``:

    emb_t  = RMSNorm(e_t + a_D)        (diffusers: ``time_embed.norm`` of ``time_embed.time_proj``)
    lora_t = l_t + a_3D                (diffusers: ``time_embed.t_embedder``)

Frame-replace conditioning, as Cosmos' Video2World sampler: latent frame 0 of the input is the clean
context latent, the condition-mask channel is 1 there, and its timestep is that of the tiny
conditioning noise ``sigma_cond = 1e-4``. No text: the text embedding is zero, and then every
cross-attention is exactly zero (the K/V/output projections of the Predict2 blocks have no bias and the
RMS norm of zero is zero), so the blocks skip it; this is Cosmos' own action-conditioned inference.

Rectified-flow mapping. Cosmos samples EDM states ``x_s = x_0 + s eps`` (``s`` up to 80) and calls the
network ``F`` as (``diffusers.Cosmos2VideoToWorldPipeline``)

    t = s / (1 + s),  c_in = c_skip = 1 - t,  c_out = -t,   x0_hat = c_skip x_s + c_out F(c_in x_s, t).

Since ``c_in x_s = (1 - t) x_0 + t eps`` is exactly rlwg's ``x_t`` and ``x0_hat = x_t - t F``, the
network input is our ``x_t``, its timestep input is our ``t`` unchanged (no scaling), and its output
``F = eps - x_0`` is our velocity target. So ``sigma`` of the protocol is fed straight through.

Speed options (``checkpoint_blocks``, ``compile_blocks``, ``configure_blocks``). With
``gradient_checkpointing`` on, only the first ``checkpoint_blocks`` blocks are recomputed in backward
(the last ones keep their activations; their backward runs first, so their memory is freed before the
first recompute). ``compile_blocks`` runs each block's computation through one ``torch.compile``d
function (``dynamic=False``; all blocks share its graph). Both change no module: the blocks stay the
plain diffusers blocks in ``model.blocks`` (FSDP's ``fully_shard`` and ``checkpoint_wrapper`` apply to
them as before, in either order with these options, their hooks run eagerly around the compiled
computation), and the state-dict keys and ``save_pretrained`` output stay the same. Their measured
effect at the paper's scale is in ``benchmarks/results/cosmos.md``.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch
import torch.nn as nn
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from rlwg.models.protocols import WorldModelModule

try:
    from diffusers import AutoencoderKLWan, CosmosTransformer3DModel
    from diffusers.configuration_utils import ConfigMixin, register_to_config
    from diffusers.models.modeling_utils import ModelMixin
    from diffusers.models.transformers.transformer_cosmos import CosmosTransformerBlock
except ImportError as err:  # pragma: no cover - only without the extra
    raise ImportError(
        "rlwg.models.cosmos needs diffusers>=0.35: install the extra with `pip install 'rlwg[cosmos]'`"
    ) from err

__all__ = [
    "COSMOS_PRESETS",
    "WAN_PRESETS",
    "CosmosActionEmbedder",
    "CosmosActionWorldModel",
    "WanAutoencoder",
    "ZeroTextCosmosBlock",
    "conditioning_timestep",
    "transformer_flops",
]

# Transformer configs (diffusers names). The 2B one is diffusers' conversion of
# Cosmos-Predict2-2B-Video2World; the tiny one is diffusers' own Video2World pipeline test size, which
# differs from it in size, rope scale and position embedding only.
_COSMOS_2B = dict(
    in_channels=16 + 1,
    out_channels=16,
    num_attention_heads=16,
    attention_head_dim=128,
    num_layers=28,
    mlp_ratio=4.0,
    text_embed_dim=1024,
    adaln_lora_dim=256,
    max_size=(128, 240, 240),
    patch_size=(1, 2, 2),
    rope_scale=(1.0, 3.0, 3.0),
    concat_padding_mask=True,
    extra_pos_embed_type=None,
)
COSMOS_PRESETS: dict[str, dict] = {
    "cosmos_predict2_2b": _COSMOS_2B,
    "cosmos_tiny": {
        **_COSMOS_2B,
        # the blocks' size, then the embeddings' sizes and positions
        **{"num_attention_heads": 2, "attention_head_dim": 16, "num_layers": 2, "mlp_ratio": 2.0},
        **{"text_embed_dim": 32, "adaln_lora_dim": 4, "max_size": (4, 32, 32), "rope_scale": (2.0, 1.0, 1.0)},
        "extra_pos_embed_type": "learnable",
    },
}

# AutoencoderKLWan configs: the Wan2.1 VAE (diffusers' defaults, with the checkpoint's latent
# mean/std) and diffusers' test size.
WAN_PRESETS: dict[str, dict] = {
    "wan2.1": dict(),
    "wan_tiny": dict(base_dim=3, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1),
}

TRANSFORMER_FOLDER, VAE_FOLDER, ACTION_FOLDER = "transformer", "vae", "action_embedder"


def conditioning_timestep(sigma_cond: float) -> float:
    """The rectified-flow time of Cosmos' EDM conditioning noise, ``t = s / (1 + s)``."""
    return sigma_cond / (1.0 + sigma_cond)


def transformer_flops(config: dict, num_frames: int, height: int, width: int) -> float:
    """Matrix-product FLOPs of one forward of the action-conditioned transformer on one latent video.

    Per block and token: Q, K, V and output projections ``8 D^2``, the MLP ``4 r D^2``, attention
    ``4 L D``; plus patch embedding and output projection. Cross-attention is skipped (zero text),
    modulation runs per latent frame (negligible). ``(num_frames, height, width)`` is the latent size.
    """
    p_t, p_h, p_w = config["patch_size"]
    D = config["num_attention_heads"] * config["attention_head_dim"]
    L = (num_frames // p_t) * (height // p_h) * (width // p_w)
    patch = p_t * p_h * p_w
    in_ch = config["in_channels"] + int(config["concat_padding_mask"])
    per_block = 8 * L * D * D + 4 * config["mlp_ratio"] * L * D * D + 4 * L * L * D
    io = 2 * L * in_ch * patch * D + 2 * L * D * patch * config["out_channels"]
    return float(config["num_layers"] * per_block + io)


class CosmosActionEmbedder(ModelMixin, ConfigMixin):
    """The two action MLPs, ``(B, num_actions, action_dim) -> a_D (B, 1, D), a_3D (B, 1, 3D)``.

    A diffusers model of its own so that it saves next to ``transformer/`` in the same format and an
    unmodified Cosmos checkpoint stays loadable by diffusers. Hidden width ``4 D`` and GELU(tanh) as
    NVIDIA's action-conditioned Cosmos-Predict2; default (random) init, as the paper.
    """

    @register_to_config
    def __init__(self, hidden_size: int, action_dim: int = 6, num_actions: int = 12, mlp_ratio: float = 4.0):
        super().__init__()
        in_features, width = action_dim * num_actions, int(mlp_ratio * hidden_size)
        self.mlp_D = nn.Sequential(
            nn.Linear(in_features, width), nn.GELU(approximate="tanh"), nn.Linear(width, hidden_size)
        )
        self.mlp_3D = nn.Sequential(
            nn.Linear(in_features, width), nn.GELU(approximate="tanh"), nn.Linear(width, 3 * hidden_size)
        )

    def forward(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = actions.flatten(1).unsqueeze(1)  # (B, 1, num_actions * action_dim)
        return self.mlp_D(a), self.mlp_3D(a)  # (B, 1, D), (B, 1, 3D)


def _check_transformer_config(config) -> None:
    """Only the Predict2 Video2World family fits this wrapper; say what differs otherwise."""
    problems = []
    if config.in_channels != config.out_channels + 1:
        problems.append(
            f"in_channels={config.in_channels} must be out_channels + 1 = {config.out_channels + 1} "
            "(the latent plus Video2World's condition-mask channel)"
        )
    if config.patch_size[0] != 1:
        problems.append(f"patch_size[0]={config.patch_size[0]} must be 1 (one timestep per latent frame)")
    later = ("use_crossattn_projection", "img_context_dim_in", "controlnet_block_every_n")  # newer diffusers
    if any(getattr(config, name, None) for name in later):
        problems.append(
            "use_crossattn_projection / img_context_dim_in / controlnet_block_every_n are Cosmos-Predict2.5 "
            "/ Transfer features: their text path is not zero for zero text, so it cannot be dropped"
        )
    if problems:
        raise ValueError(
            "CosmosTransformer3DModel config does not match Cosmos-Predict2 Video2World: "
            + "; ".join(problems)
        )


def _require_folder(path: Path, sub: str) -> Path:
    folder = path / sub
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(
            f"no diffusers model at {folder} (expected {sub}/config.json and its weights): point `path` at a "
            f"diffusers-format folder holding {TRANSFORMER_FOLDER}/ and {VAE_FOLDER}/, e.g. one written by "
            "`save_pretrained` or diffusers' `convert_cosmos_to_diffusers.py`"
        )
    return folder


class CosmosActionWorldModel(WorldModelModule):
    """``WorldModel`` around ``CosmosTransformer3DModel``: actions, frame-replace context, no text.

    Build from a named preset with random weights (``preset="cosmos_predict2_2b"``) or load a local
    diffusers folder (``path=...`` with ``transformer/`` and optionally ``action_embedder/``; the action
    MLPs are created when absent). ``fps`` is the video frame rate Cosmos' temporal RoPE is scaled by
    (the 2B Video2World checkpoint was trained on 16 fps clips).

    ``gradient_checkpointing`` recomputes the blocks in backward (only where grad is enabled);
    ``checkpoint_blocks`` limits that to the first ``K`` blocks (``None``: all); ``compile_blocks``
    ``torch.compile``s each block's computation (``dynamic=False``: one compilation per input shape, the
    first call at a shape takes tens of seconds). ``configure_blocks`` changes both later; which
    setting is fastest where is measured in ``benchmarks/results/cosmos.md``.
    """

    def __init__(
        self,
        preset: str | None = None,
        path: str | None = None,
        *,
        action_dim: int = 6,
        num_actions: int = 12,
        fps: float = 16.0,
        sigma_cond: float = 1e-4,
        temporal_compression: int = 4,
        spatial_compression: int = 8,
        gradient_checkpointing: bool = False,
        checkpoint_blocks: int | None = None,
        compile_blocks: bool = False,
        torch_dtype: str | None = None,
    ):
        super().__init__()
        if (preset is None) == (path is None):
            raise ValueError(
                f"give exactly one of preset= (one of {sorted(COSMOS_PRESETS)}, random weights) or path= (a "
                f"diffusers folder); got preset={preset!r}, path={path!r}"
            )
        dtype = _dtype(torch_dtype)
        if preset is not None:
            if preset not in COSMOS_PRESETS:
                raise ValueError(f"unknown Cosmos preset {preset!r}; choose one of {sorted(COSMOS_PRESETS)}")
            transformer = CosmosTransformer3DModel(**COSMOS_PRESETS[preset])
            action_embedder = None
        else:
            root = Path(path)
            transformer = CosmosTransformer3DModel.from_pretrained(_require_folder(root, TRANSFORMER_FOLDER))
            action_embedder = None
            if (root / ACTION_FOLDER / "config.json").is_file():
                action_embedder = CosmosActionEmbedder.from_pretrained(root / ACTION_FOLDER)
        _check_transformer_config(transformer.config)
        hidden = transformer.config.num_attention_heads * transformer.config.attention_head_dim
        if action_embedder is None:
            action_embedder = CosmosActionEmbedder(hidden, action_dim=action_dim, num_actions=num_actions)
        got = (
            action_embedder.config.hidden_size,
            action_embedder.config.action_dim,
            action_embedder.config.num_actions,
        )
        if got != (hidden, action_dim, num_actions):
            raise ValueError(
                f"action_embedder/ has (hidden_size, action_dim, num_actions)={got} but the transformer and "
                f"arguments need {(hidden, action_dim, num_actions)}: delete {ACTION_FOLDER}/ to start new "
                "action MLPs, or pass the action_dim / num_actions it was trained with"
            )
        self.transformer = transformer if dtype is None else transformer.to(dtype)
        for block in self.transformer.transformer_blocks:
            # Same parameters and state-dict keys, the zero-text forward below; the swapped blocks stay
            # plain modules, so FSDP and activation-checkpoint wrappers apply to them as to any block.
            block.__class__ = ZeroTextCosmosBlock
            # Zero text makes every cross-attention exactly 0, so these weights never get a gradient;
            # frozen, they stay out of the optimizer and DDP's unused-parameter check, and save unchanged.
            block.attn2.requires_grad_(False)
            block.norm2.requires_grad_(False)
        self.action_embedder = action_embedder if dtype is None else action_embedder.to(dtype)
        self.action_dim, self.num_actions, self.fps = action_dim, num_actions, fps
        self.t_cond = conditioning_timestep(sigma_cond)
        self.temporal_compression, self.spatial_compression = temporal_compression, spatial_compression
        self.gradient_checkpointing = gradient_checkpointing
        self.latent_channels = transformer.config.out_channels
        self.checkpoint_blocks: int | None = None
        self.compile_blocks = False
        self.configure_blocks(checkpoint_blocks=checkpoint_blocks, compile_blocks=compile_blocks)

    def configure_blocks(self, *, checkpoint_blocks=..., compile_blocks=...) -> None:
        """Set how the blocks run; an argument left out keeps its current value.

        ``checkpoint_blocks``: ``None`` (every block) or ``K`` in ``[0, num_layers]``, the first ``K``
        blocks activation-checkpointed when ``gradient_checkpointing`` is on (no effect when it is off).
        ``compile_blocks``: run each block's computation ``torch.compile``d (``dynamic=False``) or eager.
        Neither wraps nor replaces a block, so it can be called before or after FSDP / checkpoint
        wrappers are applied to ``model.blocks`` and leaves the state dict unchanged.
        """
        n = len(self.blocks)
        if checkpoint_blocks is not ...:
            ok = checkpoint_blocks is None or (
                isinstance(checkpoint_blocks, int)
                and not isinstance(checkpoint_blocks, bool)
                and 0 <= checkpoint_blocks <= n
            )
            if not ok:
                raise ValueError(
                    f"checkpoint_blocks must be None (all {n} blocks) or an int in [0, {n}] (how many of the "
                    f"first blocks are activation-checkpointed; the model has {n}), got {checkpoint_blocks!r}"
                )
            self.checkpoint_blocks = checkpoint_blocks
        if compile_blocks is not ...:
            if not isinstance(compile_blocks, bool):
                raise ValueError(f"compile_blocks must be True or False, got {compile_blocks!r}")
            self.compile_blocks = compile_blocks

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]:
        """``(C, T', h, w)`` of a ``T x H x W`` video under the Wan VAE and this patch size."""
        _, p_h, p_w = self.transformer.config.patch_size
        cell = self.spatial_compression * p_h, self.spatial_compression * p_w
        if (T - 1) % self.temporal_compression or H % cell[0] or W % cell[1]:
            raise ValueError(
                f"video {T}x{H}x{W} does not fit the Wan VAE and patch size: T - 1 must be a multiple of "
                f"{self.temporal_compression} (13 frames -> 4 latent frames), H a multiple of {cell[0]} and "
                f"W of {cell[1]}"
            )
        return (
            self.latent_channels,
            (T - 1) // self.temporal_compression + 1,
            H // self.spatial_compression,
            W // self.spatial_compression,
        )

    @property
    def blocks(self) -> nn.ModuleList:
        """The transformer blocks (what FSDP shards and activation checkpointing wraps)."""
        return self.transformer.transformer_blocks

    def trainable_modules(self) -> list[nn.Module]:
        """Full SFT / GRPO of the DiT and the action MLPs (paper: all DiT parameters, VAE frozen)."""
        return [self.transformer, self.action_embedder]

    def velocity(
        self, x_t: Tensor, sigma: Tensor, context_latent: Tensor, actions: Tensor, action_mask: Tensor | None
    ) -> Tensor:
        """Velocity ``eps - x_0`` at rectified-flow time ``sigma``; zero on the context frame (kept fixed).

        ``action_mask`` ``(B,)`` (or per action ``(B, T-1)``), False where the actions are dropped for
        classifier-free guidance: those actions enter the MLPs as zeros (Cosmos has no null embedding).
        """
        tr = self.transformer
        cfg = tr.config
        B, C, Tl, h, w = x_t.shape
        dtype = tr.patch_embed.proj.weight.dtype
        if action_mask is not None:
            actions = actions * action_mask.to(actions.dtype).reshape(B, -1, 1)  # (B, T-1, 6)

        # Frame-replace conditioning and Cosmos' extra input channels.
        x = torch.cat([context_latent, x_t[:, :, 1:]], dim=2).to(dtype)  # (B, C, T', h, w)
        cond_mask = x.new_zeros(B, 1, Tl, h, w)  # (B, 1, T', h, w)
        cond_mask[:, :, 0] = 1.0
        extra = [cond_mask, x.new_zeros(B, 1, Tl, h, w)] if cfg.concat_padding_mask else [cond_mask]
        x = torch.cat([x, *extra], dim=1)  # (B, C + 1 [+ 1], T', h, w)

        rope = tr.rope(x, fps=self.fps)  # (cos, sin), each (L, head_dim)
        extra_pos = tr.learnable_pos_embed(x) if tr.learnable_pos_embed is not None else None  # (B, L, D)

        # Per-latent-frame timestep embedding plus the action embeddings (before the norm).
        t = sigma.to(torch.float32).clone()  # (B, T')
        t[:, 0] = self.t_cond
        e_t = tr.time_embed.time_proj(t.flatten()).view(B, Tl, -1).to(dtype)  # (B, T', D)
        lora_t = tr.time_embed.t_embedder(e_t)  # (B, T', 3D)
        a_D, a_3D = self.action_embedder(actions.to(dtype))  # (B, 1, D), (B, 1, 3D)
        emb = tr.time_embed.norm(e_t + a_D).unsqueeze(2)  # (B, T', 1, D)
        lora = (lora_t + a_3D).unsqueeze(2)  # (B, T', 1, 3D)

        p_t, p_h, p_w = cfg.patch_size
        hidden = tr.patch_embed(x).flatten(1, 3)  # (B, L, D), L = T' * h/p_h * w/p_w
        recompute = self.gradient_checkpointing and torch.is_grad_enabled()
        num_checkpointed = len(self.blocks) if self.checkpoint_blocks is None else self.checkpoint_blocks
        compiled = self.compile_blocks
        for i, block in enumerate(self.blocks):
            if recompute and i < num_checkpointed:
                hidden = checkpoint(
                    block, hidden, emb, lora, rope, extra_pos, compiled=compiled, use_reentrant=False
                )  # (B, L, D)
            else:
                hidden = block(hidden, emb, lora, rope, extra_pos, compiled=compiled)  # (B, L, D)

        hidden = _modulated(tr.norm_out, hidden, emb, lora[..., : 2 * hidden.shape[-1]], Tl)  # (B, L, D)
        hidden = tr.proj_out(hidden)  # (B, L, p_h * p_w * p_t * C)
        hidden = hidden.unflatten(2, (p_h, p_w, p_t, -1))  # (B, L, p_h, p_w, p_t, C)
        hidden = hidden.unflatten(1, (Tl // p_t, h // p_h, w // p_w))  # (B, T', h', w', p_h, p_w, p_t, C)
        v = hidden.permute(0, 7, 1, 6, 2, 4, 3, 5).reshape(B, C, Tl, h, w)  # (B, C, T', h, w)
        return torch.cat([torch.zeros_like(v[:, :, :1]), v[:, :, 1:]], dim=2)  # (B, C, T', h, w)

    def _check_inputs(self, x_t, sigma, context_latent, actions, action_mask) -> None:
        self._check_shapes(x_t, sigma, context_latent, actions, num_actions=self.num_actions)
        B, _, _, h, w = x_t.shape
        if action_mask is not None and action_mask.shape not in ((B,), (B, self.num_actions)):
            raise ValueError(
                f"action_mask must be (B,) or (B, {self.num_actions}), got {tuple(action_mask.shape)}"
            )
        _, p_h, p_w = self.transformer.config.patch_size
        if h % p_h or w % p_w:
            raise ValueError(f"latent size {h}x{w} must be a multiple of the patch size {p_h}x{p_w}")

    @classmethod
    def from_pretrained(cls, path: str | Path, **kwargs) -> CosmosActionWorldModel:
        """Load ``path/transformer`` (and ``path/action_embedder`` when present)."""
        return cls(path=str(path), **kwargs)

    def save_pretrained(self, path: str | Path) -> None:
        """Write ``path/transformer`` and ``path/action_embedder`` in diffusers format, each folder
        atomically (``rlwg.files.atomic_folder``)."""
        from rlwg.files import atomic_folder

        root = Path(path)
        for folder, module in ((TRANSFORMER_FOLDER, self.transformer), (ACTION_FOLDER, self.action_embedder)):
            with atomic_folder(root / folder) as tmp:
                module.save_pretrained(tmp)


def _modulated(norm: nn.Module, hidden: torch.Tensor, emb: torch.Tensor, lora: torch.Tensor, Tl: int):
    """Cosmos' adaLN(-Zero) with LoRA, with shift/scale/gate computed once per latent frame.

    diffusers broadcasts the modulation to every token first; computing it per frame and broadcasting
    over the frame's tokens is the same arithmetic on fewer rows.
    """
    B, L, D = hidden.shape
    mod = norm.linear_2(norm.linear_1(norm.activation(emb))) + lora  # (B, T', 1, k D)
    chunks = mod.chunk(mod.shape[-1] // D, dim=-1)  # k x (B, T', 1, D)
    x = norm.norm(hidden).view(B, Tl, L // Tl, D)  # (B, T', h' w', D)
    x = (x * (1 + chunks[1]) + chunks[0]).view(B, L, D)  # (B, L, D)
    if len(chunks) == 3:
        return x, chunks[2]  # (B, L, D), gate (B, T', 1, D)
    return x


def _gated(hidden: torch.Tensor, gate: torch.Tensor, update: torch.Tensor) -> torch.Tensor:
    B, L, D = hidden.shape
    Tl = gate.shape[1]
    return hidden + (gate * update.view(B, Tl, L // Tl, D)).view(B, L, D)  # (B, L, D)


class ZeroTextCosmosBlock(CosmosTransformerBlock):
    """``CosmosTransformerBlock`` with zero text: self-attention and MLP (its cross-attention is 0).

    Never built directly: ``CosmosActionWorldModel`` re-classes the loaded diffusers blocks, keeping
    their parameters, so its forward takes the per-latent-frame embeddings: ``hidden (B, L, D)``,
    ``emb (B, T', 1, D)``, ``lora (B, T', 1, 3D)``, ``rope`` (cos, sin) ``(L, head_dim)`` each,
    ``extra_pos (B, L, D)`` or None. ``compiled=True`` runs the same computation through the shared
    ``torch.compile``d function; module hooks (FSDP, checkpoint wrappers) stay outside it, in eager.
    """

    def forward(self, hidden, emb, lora, rope, extra_pos, *, compiled: bool = False) -> torch.Tensor:
        if compiled:
            return _compiled_block_forward()(self, hidden, emb, lora, rope, extra_pos)  # (B, L, D)
        return self.block_forward(hidden, emb, lora, rope, extra_pos)  # (B, L, D)

    def block_forward(self, hidden, emb, lora, rope, extra_pos) -> torch.Tensor:
        """The eager computation of ``forward``, ``(B, L, D) -> (B, L, D)``."""
        Tl = emb.shape[1]
        if extra_pos is not None:
            hidden = hidden + extra_pos  # (B, L, D)
        x, gate = _modulated(self.norm1, hidden, emb, lora, Tl)  # (B, L, D), (B, T', 1, D)
        hidden = _gated(hidden, gate, self.attn1(x, image_rotary_emb=rope))  # (B, L, D)
        x, gate = _modulated(self.norm3, hidden, emb, lora, Tl)  # (B, L, D), (B, T', 1, D)
        return _gated(hidden, gate, self.ff(x))  # (B, L, D)


@functools.cache
def _compiled_block_forward():
    """``ZeroTextCosmosBlock.block_forward`` under ``torch.compile(dynamic=False)``, made on first use.

    One compiled function for every block of every model: the block is an argument, its parameters are
    graph inputs, so blocks of the same shapes share one graph (a new input shape compiles anew).
    """
    return torch.compile(ZeroTextCosmosBlock.block_forward, dynamic=False)


def _dtype(name: str | None) -> torch.dtype | None:
    if name is None:
        return None
    table = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
    if name not in table:
        raise ValueError(f"torch_dtype must be one of {sorted(table)} or None, got {name!r}")
    return table[name]


class WanAutoencoder(nn.Module):
    """Frozen ``Autoencoder`` around diffusers' ``AutoencoderKLWan`` (Wan2.1: 8x spatial, 4x causal temporal).

    ``encode`` maps ``[0, 1]`` pixels to ``[-1, 1]``, takes the posterior mean (deterministic; the frozen
    VAE is part of the reward pipeline) and normalises with the checkpoint's per-channel
    ``latents_mean`` / ``latents_std`` (Cosmos' ``sigma_data = 1``); ``decode`` inverts both.
    13 frames -> 4 latent frames.
    """

    def __init__(self, preset: str | None = None, path: str | None = None, *, torch_dtype: str | None = None):
        super().__init__()
        if (preset is None) == (path is None):
            raise ValueError(
                f"give exactly one of preset= (one of {sorted(WAN_PRESETS)}) or path= (a diffusers folder "
                f"with {VAE_FOLDER}/); got preset={preset!r}, path={path!r}"
            )
        if preset is not None:
            if preset not in WAN_PRESETS:
                raise ValueError(f"unknown Wan preset {preset!r}; choose one of {sorted(WAN_PRESETS)}")
            vae = AutoencoderKLWan(**WAN_PRESETS[preset])
        else:
            vae = AutoencoderKLWan.from_pretrained(_require_folder(Path(path), VAE_FOLDER))
        dtype = _dtype(torch_dtype)
        self.vae = (vae if dtype is None else vae.to(dtype)).eval().requires_grad_(False)
        z = vae.config.z_dim
        if len(vae.config.latents_mean) != z or len(vae.config.latents_std) != z:
            raise ValueError(f"VAE config latents_mean / latents_std must have z_dim={z} entries")
        self.register_buffer("latents_mean", torch.tensor(vae.config.latents_mean).view(1, z, 1, 1, 1), False)
        self.register_buffer("latents_std", torch.tensor(vae.config.latents_std).view(1, z, 1, 1, 1), False)
        self.temporal_compression = vae.config.scale_factor_temporal
        self.spatial_compression = vae.config.scale_factor_spatial
        self.latent_channels = z

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]:
        """``(C, T', h, w)`` of a ``T x H x W`` video: causal ``T' = 1 + (T - 1) / 4``, ``h = H / 8``."""
        s, r = self.spatial_compression, self.temporal_compression
        if (T - 1) % r or H % s or W % s:
            raise ValueError(f"video {T}x{H}x{W}: T - 1 must be a multiple of {r}, H and W multiples of {s}")
        return (self.latent_channels, (T - 1) // r + 1, H // s, W // s)

    def train(self, mode: bool = True) -> WanAutoencoder:
        """Stays in eval mode: the VAE is frozen (a Trainer's ``.train()`` must not change it)."""
        return super().train(False)

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """``(B, T, 3, H, W)`` in ``[0, 1]`` -> normalised latent ``(B, C, T', h, w)``, float32."""
        if video.ndim != 5 or video.shape[2] != 3:
            raise ValueError(f"video must be (B, T, 3, H, W) in [0, 1], got {tuple(video.shape)}")
        self.latent_shape(video.shape[1], video.shape[3], video.shape[4])  # checks the size
        dtype = self.vae.dtype
        x = (video.permute(0, 2, 1, 3, 4) * 2.0 - 1.0).to(dtype)  # (B, 3, T, H, W) in [-1, 1]
        mu = self.vae.encode(x).latent_dist.mode().float()  # (B, C, T', h, w)
        return (mu - self.latents_mean) / self.latents_std  # (B, C, T', h, w)

    @torch.no_grad()
    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Normalised latent ``(B, C, T', h, w)`` -> video ``(B, T, 3, H, W)`` in ``[0, 1]``, float32."""
        if latent.ndim != 5 or latent.shape[1] != self.latent_channels:
            raise ValueError(
                f"latent must be (B, {self.latent_channels}, T', h, w), got {tuple(latent.shape)}"
            )
        z = (latent.float() * self.latents_std + self.latents_mean).to(self.vae.dtype)  # (B, C, T', h, w)
        x = self.vae.decode(z).sample.float()  # (B, 3, T, H, W) in [-1, 1]
        return ((x + 1.0) / 2.0).clamp(0.0, 1.0).permute(0, 2, 1, 3, 4)  # (B, T, 3, H, W)

    @classmethod
    def from_pretrained(cls, path: str | Path, **kwargs) -> WanAutoencoder:
        """Load ``path/vae``."""
        return cls(path=str(path), **kwargs)

    def save_pretrained(self, path: str | Path) -> None:
        """Write ``path/vae`` in diffusers format, atomically (``rlwg.files.atomic_folder``)."""
        from rlwg.files import atomic_folder

        with atomic_folder(Path(path) / VAE_FOLDER) as tmp:
            self.vae.save_pretrained(tmp)
