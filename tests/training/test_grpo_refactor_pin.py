"""A fixed two-iteration GRPO run pinned bit for bit: SHA-256 digests of every logged metric value and every
parameter after the updates, recorded on the code as it stood before ``GRPOModule`` was split into its
pieces. A restructuring of the module must leave these numbers unchanged; a change that is meant to move
them (a new seed stream, another order of the sums) must say so and record new digests.

The digests belong to one platform and torch build (CPU kernels, float32 rounding, thread count); on
another they may differ without any change to rlwg, so the test runs only where torch's version, its CPU
kernel capability and its thread count are the ones recorded (``PLATFORM``), and is skipped elsewhere with
the difference named. To pin another platform, regenerate the digests there with ``RLWG_PIN_PRINT=1``.
"""

from __future__ import annotations

import hashlib
import os

import lightning as L
import pytest
import torch
from grpo_testing import Brightness as BrightnessBase
from grpo_testing import RandomContexts, cpu_trainer, grpo_module
from torch.utils.data import DataLoader

from rlwg.models import ActionDiT, PixelAutoencoder
from rlwg.rewards.registry import register_reward

T, H, W = 3, 8, 8
TIMING = ("sec_per_iter", "sec/", "peak_mem_gb")


@register_reward("pin_brightness", overwrite=True)
class Brightness(BrightnessBase):
    name = "pin_brightness"


class Record(L.Callback):
    """Every logged metric value of every iteration, timings left out (they are wall clock)."""

    def __init__(self) -> None:
        self.logged: list[dict[str, torch.Tensor]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        metrics = {
            k: v.detach().clone()
            for k, v in trainer.callback_metrics.items()
            if not any(k.startswith(t) for t in TIMING)
        }
        self.logged.append(metrics)


def _tiny_dit() -> ActionDiT:
    torch.manual_seed(0)
    model = ActionDiT(dim=32, depth=2, heads=2, patch_size=4, adaln_rank=8)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


CASES = {
    "group_transition": dict(update={"kl_form": "transition"}),
    "random_flow_grpo": dict(advantage={"source": "random"}, update={"kl_form": "flow_grpo"}),
    "negated_random_steps": dict(
        advantage={"source": "negated"},
        update={"timestep_selection": "random", "timestep_fraction": 0.5, "inner_epochs": 2},
        sampler={"num_steps": 4},
    ),
    "lora": dict(lora={"rank": 4, "alpha": 8.0}),
}

# where the digests were recorded: torch build, CPU kernel capability, intra-op threads
PLATFORM = {"torch": "2.13.0+cpu", "cpu_capability": "AVX2", "threads": 2}

DIGESTS = {
    "group_transition": (
        "428f6fc32f6b940d6c89ec1fc5e055187f1b546437faf794c5d720f705f296df",
        "6275c4dde899455f97f74435a4fab833d2cc913d0bd5bebe3a16afb8fa28f01e",
    ),
    "random_flow_grpo": (
        "b673c86dddd8cdfd29cf2580b23fd44a6de88bc8b0094362a859496e31ed772b",
        "55d1bab9cb889e84f8b1c52c987e7ed0caac1e82132c9966c96d9e30853b13f4",
    ),
    "negated_random_steps": (
        "238b28b89902a5aef888bb4de47b0af8a4b6862a05d026b5d47b5977aec19153",
        "ca485110cbbcd249d4843b7317a9660562ec11fa395a124261266b4774904978",
    ),
    "lora": (
        "8d377009d760debee6c401eb33831e271b4a42d68b8677cf8922dbac1a02c20f",
        "4aaee7ad915635a732cf4f56ecf33ea3d8fbbf93b76840b8aa2276e316eda762",
    ),
}


def _digest(named: dict[str, torch.Tensor] | list) -> str:
    h = hashlib.sha256()
    items = named if isinstance(named, list) else sorted(named.items())
    for key, value in items:
        h.update(key.encode())
        value = value.detach().cpu().contiguous()
        h.update(str(value.dtype).encode())
        h.update(
            value.numpy().tobytes() if value.dtype != torch.bfloat16 else value.float().numpy().tobytes()
        )
    return h.hexdigest()


def _run(case: str) -> tuple[str, str]:
    overrides = CASES[case]
    if "lora" in overrides:
        pytest.importorskip("peft")
    base = dict(
        world_model=_tiny_dit(),
        autoencoder=PixelAutoencoder(),
        geometry_evaluator=None,
        rewards=["pin_brightness"],
        group_size=4,
        sampler={"num_steps": 3, "shift": 1.0, "eta": 0.7, "seed": 11},
        update={"kl_beta": 0.5, "lr": 0.001},
    )
    module = grpo_module(base, **overrides)
    record = Record()
    cpu_trainer(2 * module.options.update.inner_epochs, callbacks=[record]).fit(
        module, DataLoader(RandomContexts(T, H, W, seed=100), batch_size=2)
    )
    assert len(record.logged) == 2
    metrics = [(f"{i}/{k}", v) for i, m in enumerate(record.logged) for k, v in sorted(m.items())]
    assert {"loss", "kl_ref", "clip_frac", "approx_kl", "grad_norm", "adv/mean"} <= set(record.logged[0])
    params = dict(module.world_model.named_parameters())
    return _digest(metrics), _digest(params)


def _platform() -> dict:
    return {
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
    }


@pytest.mark.parametrize("case", sorted(CASES))
def test_fixed_run_is_bit_identical(case):
    here = _platform()
    if here != PLATFORM and not os.environ.get("RLWG_PIN_PRINT"):
        pytest.skip(f"digests recorded on {PLATFORM}, this is {here}")
    got = _run(case)
    if os.environ.get("RLWG_PIN_PRINT"):
        print(f'\n    "{case}": {got},')
    metrics, params = DIGESTS[case]
    assert got[0] == metrics, f"{case}: the logged metrics changed"
    assert got[1] == params, f"{case}: the trained parameters changed"
