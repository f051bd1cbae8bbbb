"""What a run prints and where it writes: no file in the working directory, a step bar instead of
``Epoch 4/-2``, progress lines on slow steps, a reason beside every "–", Lightning's notices filtered."""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_shipped_config_writes_under_its_own_folder(path):
    """Without ``default_root_dir`` Lightning writes ``config.yaml`` (and ``lightning_logs/``) into the
    working directory, as cosmos_tiny did."""
    root = yaml.safe_load(path.read_text())["trainer"].get("default_root_dir")
    assert isinstance(root, str) and root.startswith("runs/"), (path.name, root)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_with_a_progress_bar_counts_steps_not_epochs(path):
    """Lightning's own bar reads ``Epoch 4/-2`` on a run bounded by max_steps; rlwg's counts steps."""
    trainer = yaml.safe_load(path.read_text())["trainer"]
    if trainer.get("enable_progress_bar") is False:
        return
    paths = [cb.get("class_path") if isinstance(cb, dict) else cb for cb in trainer.get("callbacks") or []]
    assert "rlwg.training.callbacks.IterationProgressBar" in paths, path.name


def test_lightning_notices_are_filtered_and_other_messages_are_not(caplog):
    from lightning.pytorch.utilities.rank_zero import rank_zero_info

    from rlwg.training.callbacks import quiet_lightning

    quiet_lightning()
    logger = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    with caplog.at_level(logging.INFO, logger=logger.name):
        rank_zero_info("💡 Tip: For seamless cloud logging and experiment tracking, try installing litlogger")
        rank_zero_info("GPU available: False, used: False")
        rank_zero_info("[rank: 0] Seed set to 0")  # the prefix where a launcher set RANK / LOCAL_RANK
        rank_zero_info("`Trainer.fit` stopped: `max_steps=2` reached.")
        rank_zero_info("[rank: 0] resumed with lr = 0.01")
    assert [r.getMessage() for r in caplog.records] == [
        "`Trainer.fit` stopped: `max_steps=2` reached.",
        "[rank: 0] resumed with lr = 0.01",
    ]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        quiet_lightning()  # catch_warnings restored the filters: install them again inside
        warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated, use ...", FutureWarning, stacklevel=1)
        warnings.warn("Found 142 module(s) in eval mode at the start of training.", UserWarning, stacklevel=1)
        warnings.warn("the learning rate is NaN", UserWarning, stacklevel=1)
    assert [str(w.message) for w in caught] == ["the learning rate is NaN"]


def test_iteration_bar_writes_a_line_at_least_every_every_s_seconds(monkeypatch, capsys):
    from types import SimpleNamespace

    import rlwg.training.callbacks as callbacks

    clock = [0.0]
    monkeypatch.setattr(callbacks.time, "monotonic", lambda: clock[0])
    bar = callbacks.IterationProgressBar(every_n=50, line_metrics={"loss": "train/loss"}, every_s=60)
    trainer = SimpleNamespace(global_step=0, max_steps=-1, callback_metrics={"train/loss": 1.5})
    from tqdm import tqdm

    bar._train_progress_bar = tqdm(disable=True)  # no terminal: lines only
    lines = []
    for step, now in [(1, 10.0), (2, 59.0), (3, 61.0), (4, 70.0), (50, 80.0)]:
        clock[0], trainer.global_step = now, step
        bar.on_train_batch_end(trainer, None, None, None, step)
        lines.append(capsys.readouterr().out.strip())
    # 61 s after the start: a line; then none until the 50th step or 60 s more
    assert lines == ["", "", "iteration 3: loss 1.5", "", "iteration 50: loss 1.5"]
    with pytest.raises(ValueError, match="every_s"):
        callbacks.IterationProgressBar(every_s=0)


def _record(method, regime, index, rollout, T, psnr=0.5):
    return {"checkpoint": method, "regime": regime, "index": index, "rollout": rollout, "T": T, "R": T,
            "V": 0.5, "DTRI": None if T is None else 0.5, "psnr": psnr, "ssim": psnr}  # fmt: skip


def test_every_dash_in_the_tables_has_its_reason(tmp_path):
    from rlwg.evaluation.tables import write_tables

    records = [
        _record("sft", "seen", 0, 0, 1.0),
        _record("sft", "counterfactual", 0, 0, None),  # unreadable: no T, R, DTRI
        _record("oracle", "seen", 0, 0, 0.1),  # no oracle row under counterfactual actions
    ]
    paths = write_tables(records, tmp_path, methods=["sft", "oracle"], regimes=["seen", "counterfactual"])
    table1 = paths["table1.md"].read_text()
    assert "– where oracle / counterfactual has no records: the method needs the true render" in table1
    assert "– where sft / counterfactual has no readable rollout" in table1
    table2 = paths["table2.md"].read_text()  # one rollout per sequence: no within-sequence spread
    assert "σ_rollouts needs at least 2 rollouts per sequence" in table2
    full = [_record("sft", "seen", 0, k, 1.0 + k) for k in range(2)]
    clean = write_tables(full, tmp_path / "full", methods=["sft"], regimes=["seen"])
    assert "–" not in clean["table1.md"].read_text() and "–" not in clean["table2.md"].read_text()


def test_the_held_out_table_says_why_a_mean_is_missing():
    from rlwg.training.callbacks import format_table

    row = {"T": 1.0, "R": 0.1, "V": 0.5, "DTRI": math.nan, "T_se": 0.1}
    text = format_table({"SFT (before)": {"seen": row}})
    assert "nan" not in text
    assert "– : no rollout of any sequence was readable by the 3D evaluator" in text
    assert "no rollout" not in format_table({"SFT (before)": {"seen": {**row, "DTRI": 0.5}}})
