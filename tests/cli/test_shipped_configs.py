"""The shipped configs by bare name, and outputs that follow ``--trainer.default_root_dir``."""

from pathlib import Path

import pytest

from rlwg.fit import build_cli, resolve_config, shipped_config_dir, shipped_configs

REPO = Path(__file__).resolve().parents[2]


def test_bare_names_resolve_to_the_shipped_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no configs/ here: the names must come from the package
    assert {"grpo", "sft", "evaluator", "grpo_paper", "grounding", "cosmos_tiny"} <= set(shipped_configs())
    for spec in ("grpo", "grpo.yaml", "configs/grpo.yaml"):
        assert Path(resolve_config(spec)).read_bytes() == (REPO / "configs" / "grpo.yaml").read_bytes()
    assert shipped_config_dir() is not None
    with pytest.raises(SystemExit, match="shipped configs: .*grpo"):
        resolve_config("grpoo")


def test_a_file_path_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "grpo.yaml").write_text("seed_everything: 1\n")
    assert resolve_config("grpo.yaml") == "grpo.yaml"


def test_evaluator_config_exports_under_the_run_folder_never_into_the_package(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cli = build_cli(["--config", "evaluator", "--trainer.accelerator", "cpu"])
    assert cli.model.hparams.export_path == "runs/evaluator/weights/tiny_geometry"
    cli = build_cli(["--config", "evaluator", "--trainer.accelerator", "cpu",
                     "--trainer.default_root_dir", str(tmp_path / "ev")])  # fmt: skip
    assert cli.model.hparams.export_path == str(tmp_path / "ev" / "weights" / "tiny_geometry")
    from rlwg.training.callbacks import IterationProgressBar

    assert any(isinstance(cb, IterationProgressBar) for cb in cli.trainer.callbacks)  # progress on the CPU
    assert "rlwg/weights" not in (REPO / "configs" / "evaluator.yaml").read_text().split("export_path:")[1]


@pytest.mark.parametrize("config", ["grpo", "sft"])
def test_outputs_follow_default_root_dir(config, tmp_path):
    root = tmp_path / "exp"
    cli = build_cli(
        ["--config", config, "--trainer.accelerator", "cpu", "--trainer.default_root_dir", str(root)]
    )
    assert Path(cli.trainer.checkpoint_callback.dirpath) == root / "checkpoints"
    assert {Path(lg.save_dir) for lg in cli.trainer.loggers} == {root}
    # a rerun replaces last.ckpt instead of writing last-v1.ckpt beside it
    assert cli.trainer.checkpoint_callback._enable_version_counter is False


def test_every_shipped_config_derives_its_outputs_from_default_root_dir():
    import yaml

    for path in sorted((REPO / "configs").glob("*.yaml")):
        config = yaml.safe_load(path.read_text())
        trainer = config.get("trainer", {})
        loggers = trainer.get("logger") or []
        entries = [*(loggers if isinstance(loggers, list) else [loggers]), *(trainer.get("callbacks") or [])]
        for entry in entries:
            if not isinstance(entry, dict):  # a bare class path: nothing written at a path of its own
                continue
            for key in ("save_dir", "dirpath"):
                value = (entry.get("init_args") or {}).get(key)
                if value is not None:
                    assert value.startswith("${trainer.default_root_dir}"), (path.name, key, value)


def test_progress_bar_callback_yields_to_enable_progress_bar_false():
    from rlwg.training.callbacks import IterationProgressBar

    on = build_cli(["--config", "grpo"])
    assert any(isinstance(cb, IterationProgressBar) for cb in on.trainer.callbacks)
    off = build_cli(["--config", "grpo", "--trainer.enable_progress_bar", "false"])
    assert off.trainer.progress_bar_callback is None


def test_a_fresh_run_into_a_folder_with_checkpoints_is_warned_about(tmp_path):
    from rlwg.fit import _warn_on_earlier_run

    root = tmp_path / "exp"
    (root / "checkpoints").mkdir(parents=True)
    (root / "checkpoints" / "last.ckpt").write_bytes(b"")
    cli = build_cli(["--config", "grpo", "--trainer.default_root_dir", str(root)])
    with pytest.warns(UserWarning, match="holds checkpoints of an earlier run .*last.ckpt"):
        _warn_on_earlier_run(cli)
    resumed = build_cli(["--config", "grpo", "--trainer.default_root_dir", str(root),
                         "--ckpt_path", str(root / "checkpoints" / "last.ckpt")])  # fmt: skip
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _warn_on_earlier_run(resumed)
