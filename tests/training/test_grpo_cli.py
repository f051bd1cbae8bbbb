"""``python -m rlwg.fit --config configs/grpo.yaml`` end to end, shrunk to two tiny iterations."""

from pathlib import Path

import pytest
import yaml

from rlwg.fit import main

CONFIG = str(Path(__file__).resolve().parents[2] / "configs" / "grpo.yaml")


def _shrunk_config(tmp_path) -> str:
    """configs/grpo.yaml with one held-out sequence per regime (the list entries cannot be overridden
    from the command line)."""
    config = yaml.safe_load(Path(CONFIG).read_text())
    for cb in config["trainer"]["callbacks"]:
        if cb["class_path"].endswith("BeforeAfterTable"):
            cb["init_args"]["num_sequences"] = 1
    path = tmp_path / "grpo_small.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def test_grpo_config_runs_and_prints_the_table(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the config's default root is runs/grpo, relative to the working directory
    root = tmp_path / "elsewhere"
    cli = main(
        [
            "--config",
            _shrunk_config(tmp_path),
            f"--trainer.default_root_dir={root}",
            "--trainer.max_steps=2",
            "--trainer.val_check_interval=2",
            "--model.init_args.group_size=2",
            "--model.init_args.sampler.num_steps=2",
            "--model.init_args.val_group_size=1",
            "--data.init_args.height=32",
            "--data.init_args.width=32",
            "--data.init_args.num_val=1",
            "--data.init_args.num_eval=1",
        ]
    )
    out = capsys.readouterr().out
    assert "GRPO held-out table, 1 sequences per regime" in out
    assert "seen" in out and "counterfactual" in out and "SFT (before)" in out and "this run" in out
    # this version ships no GPU-trained policy yet, and the table says so instead of inventing a row
    assert "no shipped GPU-trained policy 'grpo_default'" in out
    # every output follows --trainer.default_root_dir; nothing lands in the config's runs/grpo
    assert f"{root}/checkpoints (last: " in out
    assert f"CSV logs: {root}/csv" in out and f"TensorBoard logs: {root}/tensorboard" in out
    assert (root / "checkpoints" / "last.ckpt").is_file()
    assert not (tmp_path / "runs" / "grpo").exists()
    # the progress: the held-out table announced before it is measured, a line per iteration of 2
    assert "held-out T, R, V, DTRI before training (1 sequences of seen, counterfactual)" in out
    for k in (1, 2):
        line = next(ln for ln in out.splitlines() if ln.startswith(f"iteration {k}/2: "))
        assert "reward " in line and "KL " in line and "sample " in line and "update " in line, line
    metrics = next(root.rglob("metrics.csv")).read_text().splitlines()[0].split(",")
    for key in (
        "reward/sum/mean",
        "kl_ref",
        "ratio_mean",
        "clip_frac",
        "approx_kl",
        "zero_std_ratio",
        "invalid_ratio",
        "grad_norm",
        "sec_per_iter",
        "sec/sample",
        "sec/evaluate",
        "sec/rewards",
        "sec/update",
        "adv/std",
        "reward/trans/mean",
        "val/reward",
    ):
        assert key in metrics, key
    assert cli.trainer.global_step == 2
    # the phase timings partition the iteration: each positive, together at most its wall time
    import csv

    rows = [r for r in csv.DictReader(open(next(root.rglob("metrics.csv")))) if r["sec_per_iter"]]
    assert len(rows) == 2
    for r in rows:
        parts = [float(r[f"sec/{k}"]) for k in ("sample", "evaluate", "rewards", "update")]
        assert all(x > 0 for x in parts) and sum(parts) <= float(r["sec_per_iter"]) + 1e-6


@pytest.mark.parametrize(
    "override, key",
    [
        ("--model.init_args.no_such_option=1", "no_such_option"),
        ("--model.init_args.group_size=four", "group_size"),
    ],
)
def test_grpo_config_rejects_bad_keys_by_name(override, key, capsys):
    with pytest.raises(SystemExit):
        main(["--config", CONFIG, override])
    assert key in capsys.readouterr().err
