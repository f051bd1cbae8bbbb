"""World models ``W_theta`` (paper 3.1) and the autoencoders whose latents they denoise."""

from rlwg.models.action_dit import (
    ACTIONDIT_PRESETS,
    GROWABLE_OPTIONS,
    ActionDiT,
    ActionDiT_B,
    ActionDiT_CPU,
    ActionDiT_S,
)
from rlwg.models.autoencoder import PixelAutoencoder
from rlwg.models.loading import load_world_model
from rlwg.models.pretrained import build_world_model, load_pretrained, read_pretrained_config, save_pretrained
from rlwg.models.protocols import Autoencoder, WorldModel

__all__ = [
    "ACTIONDIT_PRESETS",
    "GROWABLE_OPTIONS",
    "ActionDiT",
    "ActionDiT_B",
    "ActionDiT_CPU",
    "ActionDiT_S",
    "Autoencoder",
    "PixelAutoencoder",
    "WorldModel",
    "build_world_model",
    "load_pretrained",
    "load_world_model",
    "read_pretrained_config",
    "save_pretrained",
]
