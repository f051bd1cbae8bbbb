"""A tiny deterministic training run and an export, run as a child process the fault tests can SIGKILL.

``python _fault_child.py fit ROOT MAX_STEPS [--kill-at STEP] [--ckpt PATH] [--lr LR]``: fits ``Line`` with a
ModelCheckpoint that monitors a validation value that never improves after the first validation (so
Lightning alone would leave ``last.ckpt`` at that step) and a ResumeGuard; with ``--kill-at`` the write of
the checkpoint of that global step stalls half-way (after a marker file ``ROOT/stalled``) until killed.
Writes the final weights to ``ROOT/final.pt``.

``python _fault_child.py export PATH [--kill]``: ``save_pretrained`` of a fixed tiny ActionDiT; with
``--kill`` the weights file stalls half-written (marker ``PATH.stalled``).
"""

import argparse
import sys
import time
from pathlib import Path

import lightning as L
import torch
from torch import nn
from torch.utils.data import TensorDataset

from rlwg.data.loader import ResumableDataLoader
from rlwg.training.checkpointing import ResumeGuard


class Line(L.LightningModule):
    """Least squares of a 4 -> 1 linear map with AdamW; deterministic given the batches."""

    def __init__(self, lr: float = 0.05) -> None:
        super().__init__()
        self.save_hyperparameters()
        torch.manual_seed(0)
        self.net = nn.Linear(4, 1)

    def training_step(self, batch, batch_idx):
        x, y = batch
        loss = (self.net(x) - y).square().mean()
        self.log("train/loss", loss)
        return loss

    def validation_step(self, batch, batch_idx):
        self.log("val/reward", -float(self.global_step))  # the first validation stays the best

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=0.1)


def data():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(12, 4, generator=g)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]]) + 0.1 * torch.randn(12, 1, generator=g)
    return TensorDataset(x, y)


def stall_after_half(marker: Path, when=lambda obj: True):
    """Replace torch.save by one that writes half of the bytes, drops ``marker`` and waits to be killed."""
    real = torch.save

    def save(obj, f, *args, **kwargs):
        if not when(obj):
            return real(obj, f, *args, **kwargs)
        import io

        buffer = io.BytesIO()
        real(obj, buffer)
        with open(f, "wb") as out:
            out.write(buffer.getvalue()[: len(buffer.getvalue()) // 2])
            out.flush()
        marker.touch()
        time.sleep(120)

    torch.save = save


def fit(root: Path, max_steps: int, kill_at: int | None, ckpt: str | None, lr: float) -> None:
    if kill_at is not None:
        stall_after_half(root / "stalled", when=lambda obj: obj.get("global_step") == kill_at)
    checkpoint = L.pytorch.callbacks.ModelCheckpoint(
        dirpath=root / "checkpoints", monitor="val/reward", mode="max", save_last=True
    )
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=max_steps,
        val_check_interval=2,
        check_val_every_n_epoch=None,
        limit_val_batches=1,
        num_sanity_val_steps=0,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[checkpoint, ResumeGuard()],
        default_root_dir=root,
    )
    module = Line(lr=lr)
    loader = ResumableDataLoader(data(), batch_size=2, shuffle=True, seed=3)
    trainer.fit(module, loader, val_dataloaders=ResumableDataLoader(data(), batch_size=2), ckpt_path=ckpt)
    torch.save({k: v.clone() for k, v in module.state_dict().items()}, root / "final.pt")


def export(path: Path, kill: bool) -> None:
    import rlwg.models.pretrained as pretrained
    from rlwg.models import ActionDiT

    if kill:
        real = pretrained.save_file

        def stalled(tensors, filename, *args, **kwargs):
            real(tensors, filename, *args, **kwargs)
            data = Path(filename).read_bytes()
            Path(filename).write_bytes(data[: len(data) // 2])
            Path(f"{path}.stalled").touch()
            time.sleep(120)

        pretrained.save_file = stalled
    torch.manual_seed(0)
    pretrained.save_pretrained(
        ActionDiT(patch_size=4, dim=16, depth=1, heads=2), path, metadata={"stage": "test"}
    )


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=("fit", "export"))
    p.add_argument("path", type=Path)
    p.add_argument("max_steps", type=int, nargs="?", default=6)
    p.add_argument("--kill-at", type=int)
    p.add_argument("--kill", action="store_true")
    p.add_argument("--ckpt")
    p.add_argument("--lr", type=float, default=0.05)
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.what == "fit":
        fit(a.path, a.max_steps, a.kill_at, a.ckpt, a.lr)
    else:
        export(a.path, a.kill)
    sys.exit(0)
