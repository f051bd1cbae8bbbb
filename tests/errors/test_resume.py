"""What a resume guarantees: ``last.ckpt`` is the newest step whatever the monitor, a setting given on resume
is the one used (never recorded and ignored), and a checkpoint that cannot be resumed is refused before the
run writes anything."""

import lightning as L
import pytest
import torch
from _fault_child import Line, data
from lightning.pytorch.callbacks import ModelCheckpoint

from rlwg.data.loader import ResumableDataLoader
from rlwg.training.checkpointing import AtomicCheckpointIO, ResumeGuard, check_resume_checkpoint


class Lrs(L.Callback):
    """The lr of each param group at the start of training and at every step."""

    def __init__(self):
        self.start, self.steps = None, {}

    def on_train_start(self, trainer, pl_module):
        self.start = [g["lr"] for g in trainer.optimizers[0].param_groups]

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.steps[trainer.global_step] = trainer.optimizers[0].param_groups[0]["lr"]


class HalvingLine(Line):
    """``Line`` with a step schedule: the lr halves every 2 steps."""

    def configure_optimizers(self):
        opt = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr)
        schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.5 ** (k // 2))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


def _fit(root, max_steps, module, *, guard=True, ckpt_path=None, callbacks=(), batch_size=2, seed=3):
    checkpoint = ModelCheckpoint(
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
        callbacks=[checkpoint, *([ResumeGuard()] if guard else []), *callbacks],
        default_root_dir=root,
    )
    loader = ResumableDataLoader(data(), batch_size=batch_size, shuffle=True, seed=seed)
    trainer.fit(
        module, loader, val_dataloaders=ResumableDataLoader(data(), batch_size=2), ckpt_path=ckpt_path
    )
    return trainer


def _step_of(path) -> int:
    return torch.load(path, weights_only=False)["global_step"]


def test_last_ckpt_is_the_newest_step_even_when_the_monitor_stops_improving(tmp_path):
    # the monitored value is best at the first validation (step 2) and never again
    _fit(tmp_path / "lightning", 5, Line(), guard=False)
    assert _step_of(tmp_path / "lightning" / "checkpoints" / "last.ckpt") == 2  # Lightning alone: stale
    trainer = _fit(tmp_path / "guarded", 5, Line())
    last = tmp_path / "guarded" / "checkpoints" / "last.ckpt"
    assert _step_of(last) == 5 and trainer.checkpoint_callback.last_model_path == str(last)
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    names = sorted(p.name for p in last.parent.iterdir())
    assert names == ["epoch=0-step=2.ckpt", "last.ckpt"]  # the top-1 file is still the monitor's best


@pytest.mark.parametrize("module", [Line, HalvingLine])
def test_a_new_lr_on_resume_is_applied_to_the_restored_optimizer(tmp_path, module):
    _fit(tmp_path, 4, module(lr=0.04))
    lrs = Lrs()
    resumed = module(lr=0.01)
    _fit(tmp_path / "b", 8, resumed, ckpt_path=tmp_path / "checkpoints" / "last.ckpt", callbacks=[lrs])
    assert resumed.hparams.lr == 0.01
    factor = (lambda k: 0.5 ** (k // 2)) if module is HalvingLine else (lambda k: 1.0)
    assert lrs.start == [pytest.approx(0.01 * factor(4))]
    for step, lr in lrs.steps.items():
        assert lr == pytest.approx(0.01 * factor(step)), step
    # without the guard the restored optimizer keeps the checkpoint's lr: the defect this closes
    lrs, unguarded = Lrs(), module(lr=0.01)
    ckpt = tmp_path / "checkpoints" / "epoch=0-step=2.ckpt"
    _fit(tmp_path / "c", 3, unguarded, guard=False, ckpt_path=ckpt, callbacks=[lrs])
    assert lrs.start == [pytest.approx(0.04 * factor(2))]


def test_a_resume_with_another_data_layout_is_refused(tmp_path):
    _fit(tmp_path, 4, Line())
    last = tmp_path / "checkpoints" / "last.ckpt"
    with pytest.raises(ValueError, match="train loader had batch_size = 2, this run's has batch_size = 3"):
        _fit(tmp_path / "b", 8, Line(), ckpt_path=last, batch_size=3)
    with pytest.raises(ValueError, match="had seed = 3, this run's has seed = 4"):
        _fit(tmp_path / "c", 8, Line(), ckpt_path=last, seed=4)
    _fit(tmp_path / "d", 8, Line(), ckpt_path=last)  # the same layout resumes


def test_a_resume_checkpoint_is_checked_before_anything_is_written(tmp_path):
    _fit(tmp_path, 2, Line())
    good = tmp_path / "checkpoints" / "last.ckpt"
    check_resume_checkpoint(good, Line())
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(good.read_bytes()[:300])
    for path, message in [
        (tmp_path / "missing.ckpt", "missing.ckpt does not exist"),
        (broken, f"{broken} is not a readable torch file .*: resume from another checkpoint"),
    ]:
        with pytest.raises((FileNotFoundError, ValueError), match=message):
            check_resume_checkpoint(path, Line())
    with pytest.raises(ValueError, match=f"{broken} is not a readable torch file"):
        AtomicCheckpointIO().load_checkpoint(broken)
    weights_only = tmp_path / "weights.ckpt"
    torch.save({"state_dict": Line().state_dict()}, weights_only)
    with pytest.raises(ValueError, match="is not a Lightning training checkpoint"):
        check_resume_checkpoint(weights_only, Line())
    with pytest.raises(ValueError, match="holds the weights of another model than the configured SFTModule"):
        from rlwg.models import ActionDiT
        from rlwg.training import SFTModule

        check_resume_checkpoint(good, SFTModule(ActionDiT(patch_size=4, dim=16, depth=1, heads=2)))


def test_the_fit_cli_refuses_a_broken_ckpt_path_before_writing_a_logger_folder(tmp_path, monkeypatch):
    from rlwg.fit import main

    monkeypatch.chdir(tmp_path)
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(b"PK\x03\x04 not really a checkpoint")
    args = [
        "--model=rlwg.training.SFTModule",
        "--model.init_args.world_model=ActionDiT_CPU",
        "--data=rlwg.data.synthetic.SyntheticDataModule",
        "--data.init_args.num_train=2",
        f"--trainer.default_root_dir={tmp_path / 'runs'}",
        "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
        f"--trainer.logger.save_dir={tmp_path / 'runs'}",
        f"--ckpt_path={broken}",
    ]
    with pytest.raises(SystemExit, match=f"--ckpt_path: {broken} is not a readable torch file"):
        main(args)  # rlwg.usage.UsageError: one line and exit status 2 from the command line
    assert not (tmp_path / "runs").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["broken.ckpt"]
