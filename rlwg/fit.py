"""``python -m rlwg.fit --config CONFIG.yaml``: the training entry point for every stage.

One LightningCLI for SFT, GRPO and the evaluator: the config names the LightningModule and the
LightningDataModule by ``class_path``/``init_args`` (subclass mode), and the Trainer, strategy,
loggers and callbacks come from the same file. Unknown or ill-typed keys are rejected by
jsonargparse with the offending key's name. Every run gets a ``rlwg.training.checkpointing.ResumeGuard``
(unless the config lists one): checkpoints are written atomically and ``last.ckpt`` always holds the
newest step. ``--ckpt_path`` is checked (readable, weights of the configured module) before the trainer
writes anything.
"""

from __future__ import annotations

from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.cli import LightningCLI

from rlwg.training.checkpointing import ResumeGuard, check_resume_checkpoint


class RLWGCLI(LightningCLI):
    def add_arguments_to_parser(self, parser):
        parser.add_argument(
            "--ckpt_path",
            type=str | None,
            default=None,
            help="Resume from this Lightning checkpoint (optimizer, RNG and data position included).",
        )

    def instantiate_trainer(self, **kwargs):
        trainer = super().instantiate_trainer(**kwargs)
        if not any(isinstance(cb, ResumeGuard) for cb in trainer.callbacks):
            trainer.callbacks.append(ResumeGuard())  # last: every other callback's state is already updated
        return trainer


def main(args: list[str] | None = None) -> RLWGCLI:
    cli = RLWGCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        run=False,
        args=args,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"prog": "python -m rlwg.fit", "description": __doc__.splitlines()[0]},
    )
    ckpt_path = cli.config.get("ckpt_path")
    if ckpt_path is not None:
        check_resume_checkpoint(ckpt_path, cli.model)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=ckpt_path)
    return cli


if __name__ == "__main__":
    main()
