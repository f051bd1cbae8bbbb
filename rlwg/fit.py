"""``python -m rlwg.fit --config CONFIG``: the training entry point for every stage.

One LightningCLI for SFT, GRPO and the evaluator: the config names the LightningModule and the
LightningDataModule by ``class_path``/``init_args`` (subclass mode), and the Trainer, strategy,
loggers and callbacks come from the same file. Unknown or ill-typed keys are rejected by
jsonargparse with the offending key's name. Every run gets a ``rlwg.training.checkpointing.ResumeGuard``
(unless the config lists one): checkpoints are written atomically and ``last.ckpt`` always holds the
newest step. ``--ckpt_path`` is checked (readable, weights of the configured module) before the trainer
writes anything.

``CONFIG`` is a path (``configs/grpo.yaml``) or the bare name of a shipped config (``grpo``, ``sft``,
``evaluator``, ...: the files of the repository's ``configs/``, installed with the package as
``rlwg/configs``), so a pip install without a clone can run them. Configs are read in jsonargparse's
``omegaconf+`` mode: ``${trainer.default_root_dir}`` in a value is resolved after the command line,
so ``--trainer.default_root_dir DIR`` moves the logs, checkpoints and exports derived from it.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

from jsonargparse import DefaultHelpFormatter
from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.utilities import rank_zero_warn

from rlwg.training.checkpointing import ResumeGuard, check_resume_checkpoint

CONFIG_SUFFIXES = (".yaml", ".yml")


def shipped_config_dir() -> Path | None:
    """Where the shipped configs are: a wheel's ``rlwg/configs``, else the source tree's ``configs/``."""
    here = Path(__file__).resolve().parent
    for folder in (here / "configs", here.parent / "configs"):  # installed; a clone or editable install
        if folder.is_dir():
            return folder
    return None


def shipped_configs() -> list[str]:
    folder = shipped_config_dir()
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder is not None else []


def resolve_config(spec: str) -> str:
    """``spec`` as given when it is a file, else the shipped config of that name (``grpo``, ``grpo.yaml``)."""
    if Path(spec).is_file():
        return spec
    name = Path(spec).name
    stem = name[: -len(Path(name).suffix)] if name.endswith(CONFIG_SUFFIXES) else name
    folder = shipped_config_dir()
    candidate = folder / f"{stem}.yaml" if folder is not None else None
    # a bare name, or the README's configs/NAME.yaml run outside a clone
    if candidate is not None and candidate.is_file() and Path(spec).parent in (Path("."), Path("configs")):
        return str(candidate)
    raise SystemExit(
        f"rlwg.fit: --config {spec!r} is neither a file nor a shipped config; "
        f"shipped configs: {', '.join(shipped_configs()) or 'none found'}"
    )


class HelpFormatter(DefaultHelpFormatter):
    """jsonargparse's help, with a type's list of known subclasses cut to ``rlwg.models``' when it is
    long: for an ``nn.Module`` option (``world_model``) it would name every module class torch defines."""

    max_listed = 12

    def _get_help_string(self, action) -> str:
        text = super()._get_help_string(action)
        head, sep, tail = text.partition(", known subclasses: ")
        names = tail[:-1].split(", ") if sep and tail.endswith(")") else []
        if len(names) <= self.max_listed:
            return text
        # rlwg's world models and autoencoders: what these options are given
        shown = [n for n in names if n.startswith("rlwg.models.") and n.count(".") == 2][: self.max_listed]
        listed = ", ".join(shown) + (", " if shown else "")
        return f"{head}, known subclasses: {listed}and {len(names) - len(shown)} more; any class path works)"


def _with_resolved_configs(args: list[str]) -> list[str]:
    out = list(args)
    for i, arg in enumerate(out):
        if arg == "--config" and i + 1 < len(out):
            out[i + 1] = resolve_config(out[i + 1])
        elif arg.startswith("--config="):
            out[i] = "--config=" + resolve_config(arg.split("=", 1)[1])
    return out


class RLWGArgumentParser(LightningArgumentParser):
    """The CLI's parser; the nested parsers of ``--model.help CLASS`` are built by its class, so the
    help formatter is a default of the class rather than an argument of one instance."""

    def __init__(self, *args, formatter_class=HelpFormatter, **kwargs):
        import rlwg.models  # noqa: F401  (its classes are the ones the help names)

        super().__init__(*args, formatter_class=formatter_class, **kwargs)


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

    def before_instantiate_classes(self) -> None:
        # A config's progress bar or checkpoint callback yields to --trainer.enable_progress_bar false
        # or --trainer.enable_checkpointing false, which Lightning would otherwise refuse beside it.
        from lightning.pytorch.callbacks import ModelCheckpoint, ProgressBar

        trainer = self.config.get("trainer")
        if trainer is None:
            return
        flags = (("enable_progress_bar", ProgressBar), ("enable_checkpointing", ModelCheckpoint))
        off = [cls for flag, cls in flags if trainer.get(flag) is False]
        if off and trainer.get("callbacks"):
            trainer["callbacks"] = [cb for cb in trainer["callbacks"] if not _is_a(cb, tuple(off))]


def _is_a(callback, classes: tuple[type, ...]) -> bool:
    """Whether a callback of the config (a class_path spec or an instance) is one of ``classes``."""
    path = getattr(callback, "class_path", None)
    if not isinstance(path, str):
        return isinstance(callback, classes)
    module, _, name = path.rpartition(".")
    cls = getattr(importlib.import_module(module), name, None)
    return isinstance(cls, type) and issubclass(cls, classes)


def _warn_on_earlier_run(cli: RLWGCLI) -> None:
    """A fresh run into a folder that holds an earlier run's checkpoints replaces its ``last.ckpt``."""
    if cli.config.get("ckpt_path"):
        return
    for cb in cli.trainer.callbacks:
        if isinstance(cb, ModelCheckpoint) and cb.dirpath and Path(cb.dirpath).is_dir():
            old = sorted(p.name for p in Path(cb.dirpath).glob("*.ckpt"))
            if old:
                rank_zero_warn(
                    f"{cb.dirpath} holds checkpoints of an earlier run ({', '.join(old[:4])}"
                    f"{', ...' if len(old) > 4 else ''}); this run writes over them. For a separate run "
                    "pass --trainer.default_root_dir DIR; to continue that one, --ckpt_path "
                    f"{Path(cb.dirpath) / 'last.ckpt'}"
                )


def build_cli(args: list[str] | None = None) -> RLWGCLI:
    """The parsed and instantiated CLI (trainer, model, data) of ``args``, not yet fitted."""
    if importlib.util.find_spec("omegaconf") is None:
        # without it jsonargparse stops with the bare message "error: 'omegaconf+'"
        raise SystemExit(
            "python -m rlwg.fit reads configs in jsonargparse's 'omegaconf+' mode (${...} interpolation), "
            "which needs omegaconf: pip install 'omegaconf>=2.3' (or pip install -e '.[dev]')"
        )
    if args is None:  # the command line itself, so that LightningCLI reads it as its own
        sys.argv[1:] = _with_resolved_configs(sys.argv[1:])
    else:
        args = _with_resolved_configs(args)
    return RLWGCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        run=False,
        args=args,
        save_config_kwargs={"overwrite": True},
        parser_class=RLWGArgumentParser,
        parser_kwargs={
            "prog": "python -m rlwg.fit",
            "description": __doc__.splitlines()[0],
            "parser_mode": "omegaconf+",
        },
    )


def main(args: list[str] | None = None) -> RLWGCLI:
    cli = build_cli(args)
    _warn_on_earlier_run(cli)
    ckpt_path = cli.config.get("ckpt_path")
    if ckpt_path is not None:
        check_resume_checkpoint(ckpt_path, cli.model)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=ckpt_path)
    return cli


if __name__ == "__main__":
    main()
