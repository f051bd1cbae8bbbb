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

A mistake is answered in one line that names the option or file and says what to do, with exit status 2
and no traceback (``RLWG_TRACEBACK=1`` shows it): an unknown or ill-typed key, an option the module's
checks refuse, a missing ``--ckpt_path``, a config that needs a GPU on a machine without one, and a data
error raised before the first training step (the folders the failed run created are removed). On the CPU
a ``bf16`` precision becomes ``32-true`` and loader workers are capped at the cores less one, each
change said in a line. Lightning's notices that tell a user of rlwg nothing are filtered.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import inspect
import os
import re
import shutil
import sys
from pathlib import Path

import torch
from jsonargparse import DefaultHelpFormatter
from lightning.pytorch import LightningDataModule, LightningModule
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn

from rlwg.options import OptionsError
from rlwg.training.callbacks import quiet_lightning
from rlwg.training.checkpointing import ResumeGuard, check_resume_checkpoint
from rlwg.usage import UsageError, parse_error, run_program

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
    raise UsageError(
        f"--config {spec!r} is neither a file nor a shipped config; "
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


PROG = "python -m rlwg.fit"
# the lines of jsonargparse's union report that say nothing about the mistake
_NOISE = (
    "Subtypes:", "Errors:", "Given value", "Does not validate against any of the Union",
    "Expected a <class 'NoneType'>",
)  # fmt: skip
_NOT_ACCEPTED = re.compile(
    r"Parser key \"(?P<key>[\w.]+)\": Problem with given class_path '(?P<cls>[\w.]+)': "
    r"(?:Option '(?P<option>[\w.]+)' is not accepted|unrecognized arguments: --(?P<nested>[\w.]+))"
)


def _typed_flag(argv: list[str], name: str) -> str | None:
    """The command-line flag the user typed that ends in ``name`` (``--model.init_args.group_sizee``)."""
    for arg in argv:
        flag = arg.split("=", 1)[0]
        if flag.startswith("--") and (flag.endswith("." + name) or flag == "--" + name):
            return flag
    return None


def _class(class_path: str):
    module, _, name = class_path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return None


def _close_parameters(class_path: str, name: str) -> list[str]:
    """The constructor parameters of ``class_path`` spelled like ``name`` (for "did you mean")."""
    try:
        params = inspect.signature(_class(class_path)).parameters
    except (TypeError, ValueError):
        return []
    return difflib.get_close_matches(name, [p for p in params if p not in ("self", "args", "kwargs")], n=1)


def condense_parser_error(message: str, argv: list[str], option_strings: list[str]) -> str:
    """jsonargparse's error report (tens of lines for a misspelt key) as one line naming the flag."""
    parts = []
    for line in message.splitlines():
        text = line.strip().removeprefix("- ").strip()
        if text and not text.startswith(_NOISE):
            parts.append(text)
    text = " ".join(parts)
    match = _NOT_ACCEPTED.search(text)
    if match:
        key, cls = match["key"], match["cls"]
        name = match["option"] or match["nested"]
        flag = _typed_flag(argv, name) or f"--{key}.init_args.{name}"
        renamed = getattr(_class(cls), "RENAMED_OPTIONS", {}).get(name)
        close = _close_parameters(cls, name.split(".", 1)[0]) if match["option"] else []
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        if renamed:
            hint = f" (it is {renamed} now: the options are grouped)"
        return (
            f"{flag}: {cls.rpartition('.')[2]} has no option {name!r}{hint}; "
            f"`{PROG} --{key}.help {cls}` lists its options"
        )
    unknown = re.match(r"unrecognized arguments: (--[\w.]+)", text)
    if unknown:
        close = difflib.get_close_matches(unknown[1], option_strings, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        return f"{text}{hint}; `{PROG} --help` lists the options"
    text = re.sub(r'Parser key "([\w.]+)":', r"--\1:", text)
    text = re.sub(r"Expected a <class '(\w+)'>\. Got value: (.*)", r"expected \1, got \2", text)
    text = re.sub(r"<class '(\w+)'>", r"\1", text)
    return f"{text}; `{PROG} --help` lists the options"


class RLWGArgumentParser(LightningArgumentParser):
    """The CLI's parser; the nested parsers of ``--model.help CLASS`` are built by its class, so the
    help formatter is a default of the class rather than an argument of one instance. A parse error
    of the command line is a :class:`rlwg.usage.UsageError` of one line (:func:`condense_parser_error`)."""

    typed_argv: list[str] = []  # the command line as typed (before --config names are resolved)

    def __init__(self, *args, formatter_class=HelpFormatter, **kwargs):
        import rlwg.models  # noqa: F401  (its classes are the ones the help names)

        super().__init__(*args, formatter_class=formatter_class, **kwargs)

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error:  # jsonargparse trying one alternative of a union: not the user's error
            return super().error(message, ex)
        options = list(self._option_string_actions)
        parse_error(PROG, condense_parser_error(message, self.typed_argv, options))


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
        _check_resume_path(self.config.get("ckpt_path"), trainer)
        _fit_to_this_machine(self.config, self._config_name())
        flags = (("enable_progress_bar", ProgressBar), ("enable_checkpointing", ModelCheckpoint))
        off = [cls for flag, cls in flags if trainer.get(flag) is False]
        if off and trainer.get("callbacks"):
            trainer["callbacks"] = [cb for cb in trainer["callbacks"] if not _is_a(cb, tuple(off))]

    def _config_name(self) -> str:
        """The last ``--config`` of the command line, as the user typed it."""
        argv, name = RLWGArgumentParser.typed_argv, "this config"
        for i, arg in enumerate(argv):
            if arg in ("--config", "-c") and i + 1 < len(argv):
                name = argv[i + 1]
            elif arg.startswith("--config="):
                name = arg.split("=", 1)[1]
        return name


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _fit_to_this_machine(config, name: str) -> None:
    """Refuse a GPU config where no GPU is visible (saying how to run it on the CPU); on the CPU, run
    ``bf16`` precisions as ``32-true`` (bf16 on the CPU is emulated, tens of times slower) and cap
    the loader workers at the cores less one (more only contend with the training step)."""
    trainer = config["trainer"]
    accelerator, precision = trainer.get("accelerator"), str(trainer.get("precision"))
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        fixes = ["--trainer.accelerator cpu"]
        if str(trainer.get("devices")) not in ("1", "auto"):
            fixes.append("--trainer.devices 1")
        if trainer.get("strategy") != "auto":
            fixes.append("--trainer.strategy auto")
        if precision.startswith(("bf16", "16")):
            fixes.append("--trainer.precision 32-true")
        raise UsageError(
            f"{name} runs on a GPU (trainer.accelerator: {accelerator}) and this machine has no CUDA device; "
            f"to run it on the CPU add {' '.join(fixes)} (or run --config grpo, GRPO sized for 2 CPU cores)"
        )
    if not on_cpu:
        return
    if precision.startswith(("bf16", "16")):
        trainer["precision"] = "32-true"
        print(f"[rlwg] trainer.precision {precision} -> 32-true on the CPU (bf16 there is emulated, slow)")
    data = config.get("data")
    init_args = data.get("init_args") if data is not None and hasattr(data, "get") else None
    workers = init_args.get("num_workers") if init_args is not None and hasattr(init_args, "get") else None
    cap = max(1, _cores() - 1)
    if isinstance(workers, int) and workers > cap:
        init_args["num_workers"] = cap
        print(
            f"[rlwg] data.init_args.num_workers {workers} -> {cap}: this machine has {_cores()} cores "
            "(more loader workers only contend with the training step)"
        )


def _check_resume_path(ckpt_path: str | None, trainer) -> None:
    """A ``--ckpt_path`` that does not exist, named before anything is built or written."""
    if ckpt_path is None or Path(ckpt_path).exists():
        return
    folder = Path(str(trainer.get("default_root_dir") or ".")) / "checkpoints"
    held = sorted(p.name for p in folder.glob("*.ckpt")) if folder.is_dir() else []
    where = f"{folder} holds {', '.join(held[:4])}" if held else f"this config writes them to {folder}/"
    raise UsageError(
        f"--ckpt_path {ckpt_path}: no such file; resume from a checkpoint an earlier run wrote ({where}), "
        "or leave --ckpt_path out to start a fresh run"
    )


def _root_cause(err: BaseException) -> BaseException:
    while err.__cause__ is not None:
        err = err.__cause__
    return err


def _built_class(err: BaseException) -> str | None:
    """The class whose constructor raised ``err`` (the outermost ``__init__`` in its traceback)."""
    tb = err.__traceback__
    while tb is not None:
        frame = tb.tb_frame
        if frame.f_code.co_name == "__init__" and "self" in frame.f_locals:
            return type(frame.f_locals["self"]).__name__
        tb = tb.tb_next
    return None


def configuration_error(err: BaseException) -> UsageError:
    """A ``ValueError`` or ``OSError`` of building a configured class, as one line naming the class, or
    for bad options typed on the command line, naming their flags."""
    cause = _root_cause(err)
    if isinstance(cause, OptionsError):
        flags = {name: _typed_flag(RLWGArgumentParser.typed_argv, name) for name in cause.problems}
        if all(flags.values()):
            return UsageError("; ".join(f"{flags[name]} {why}" for name, why in cause.problems.items()))
    message = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    built = _built_class(cause)
    if built and not message.startswith(built):
        message = f"{built}: {message}"
    return UsageError(message)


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
    quiet_lightning()
    RLWGArgumentParser.typed_argv = list(sys.argv[1:] if args is None else args)
    if args is None:  # the command line itself, so that LightningCLI reads it as its own
        sys.argv[1:] = _with_resolved_configs(sys.argv[1:])
    else:
        args = _with_resolved_configs(args)
    try:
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
                "prog": PROG,
                "description": __doc__.splitlines()[0],
                "parser_mode": "omegaconf+",
            },
        )
    except (ValueError, OSError) as err:  # a configured class refused its options
        raise configuration_error(err) from err


def _new_folders(trainer) -> list[Path]:
    """The folders a run would create: for each output path, its first ancestor that does not exist yet."""
    paths = [Path(trainer.default_root_dir)]
    paths += [Path(p) for lg in trainer.loggers for p in (lg.save_dir, lg.log_dir) if p]
    paths += [Path(cb.dirpath) for cb in trainer.callbacks if isinstance(cb, ModelCheckpoint) and cb.dirpath]
    new = set()
    for path in paths:
        path = path.absolute()
        while not path.parent.exists():
            path = path.parent
        if not path.exists():
            new.add(path)
    return sorted(new)


def check_data_folder(datamodule) -> None:
    """A data module reading a folder (``root``, as ``rlwg.data.SequenceDataModule``) opens its train and
    validation windows before Lightning starts, so an empty folder or a missing split is one line."""
    root = getattr(datamodule, "root", None)
    if root is None or not callable(getattr(datamodule, "dataset", None)):
        return
    for split in ("train", "val"):
        try:
            datamodule.dataset("seen", split)
        except (ValueError, OSError) as err:
            raise UsageError(f"--data.init_args.root {root}: {err}") from err


def main(args: list[str] | None = None) -> RLWGCLI:
    cli = build_cli(args)
    _warn_on_earlier_run(cli)
    ckpt_path = cli.config.get("ckpt_path")
    if ckpt_path is not None:
        try:
            check_resume_checkpoint(ckpt_path, cli.model)
        except (ValueError, OSError) as err:
            raise UsageError(f"--ckpt_path: {err}") from err
    check_data_folder(cli.datamodule)
    trainer = cli.trainer
    new_folders = _new_folders(trainer)
    # Lightning's setup (data, model on the device, the callbacks' first work) prints nothing for a while
    rank_zero_info(f"[rlwg] setting up {type(cli.model).__name__} with {type(cli.datamodule).__name__} ...")
    try:
        trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=ckpt_path)
    except (ValueError, OSError) as err:
        if trainer.fit_loop.epoch_loop.batch_progress.total.ready > 0:
            raise  # a fault of the run itself, not of what it was given
        for folder in new_folders:  # a run refused before its first step leaves nothing behind
            shutil.rmtree(folder, ignore_errors=True)
        raise configuration_error(err) from err
    return cli


if __name__ == "__main__":
    run_program(main, "rlwg.fit")
