"""SequenceDataModule on converted fixtures: the synthetic module's batch layout, the regimes, and
tiny SFT and GRPO runs through ``python -m rlwg.fit`` with configs/*_sequences.yaml."""

import csv
import math
from pathlib import Path

import pytest
import torch
import yaml
from convert_fixtures import write_coda, write_video

from rlwg.convert import main as convert
from rlwg.data import SequenceDataModule
from rlwg.data.counterfactual import mirror_actions
from rlwg.data.synthetic import SyntheticDataModule

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """A CODa fixture (train 2, eval 1 windows) and a video (the unseen regime), both at 32 x 32."""
    tmp = tmp_path_factory.mktemp("converted")
    write_coda(tmp / "CODa")
    convert(["coda", str(tmp / "CODa"), "--sequence", "3", "--out", str(tmp / "coda"), "--size", "32", "32",
             "--eval-fraction", "0.25", "--no-progress"])  # fmt: skip
    video, traj, _ = write_video(tmp / "src", n=40)
    convert(["video", str(video), str(traj), "--intrinsics", "40", "40", "31.5", "23.5", "--out",
             str(tmp / "walk"), "--size", "32", "32", "--eval-fraction", "0.5", "--no-progress"])  # fmt: skip
    return tmp


def test_batches_match_the_synthetic_module(converted):
    dm = SequenceDataModule(str(converted / "coda"), unseen_root=str(converted / "walk"), batch_size=2)
    batch = next(iter(dm.train_dataloader()))
    synth = next(iter(SyntheticDataModule(num_train=2, batch_size=2, height=32, width=32).train_dataloader()))
    for key in ("frames", "depth", "R", "t", "K", "actions", "index"):
        assert batch[key].shape == synth[key].shape, key
        assert batch[key].dtype == synth[key].dtype, key
    assert torch.isnan(batch["depth"]).all()
    assert len(dm.train_dataloader().dataset) == 2
    assert [len(dl.dataset) for dl in dm.test_dataloader()] == [1, 1, 2]  # the video: 2 of its 3 windows


def test_regimes_seen_counterfactual_unseen(converted):
    dm = SequenceDataModule(str(converted / "coda"), unseen_root=str(converted / "walk"))
    seen, cf, unseen = (dm.dataset(r, "eval") for r in ("seen", "counterfactual", "unseen"))
    s, c = seen[0], cf[0]
    assert torch.equal(s["frames"], c["frames"])  # the same context (and recorded frames)
    torch.testing.assert_close(c["actions"], mirror_actions(s["actions"]))
    assert bool(s["has_truth"]) and not bool(c["has_truth"])
    assert unseen[0]["regime"] == "unseen" and len(unseen) == 2
    # a train window is never an eval window
    train_starts = {
        tuple(x["timestamps"].tolist()) + (x["frames"].sum().item(),) for x in dm.dataset("seen", "train")
    }
    assert (tuple(s["timestamps"].tolist()) + (s["frames"].sum().item(),)) not in train_starts
    with pytest.raises(ValueError, match="unseen_root"):
        SequenceDataModule(str(converted / "coda")).dataset("unseen", "eval")
    with pytest.raises(ValueError, match="is not a folder"):
        SequenceDataModule(str(converted / "nowhere"))


def test_sft_through_the_cli_on_converted_data(converted, tmp_path):
    from rlwg.fit import main

    main([
        "--config", str(REPO / "configs" / "sft_sequences.yaml"),
        "--data.init_args.root", str(converted / "coda"),
        "--data.init_args.height", "8", "--data.init_args.width", "8", "--data.init_args.num_frames", "3",
        "--data.init_args.batch_size", "2", "--data.init_args.num_workers", "0",
        "--trainer.max_steps", "2", "--trainer.val_check_interval", "2", "--trainer.limit_val_batches", "1",
        "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false",
        "--trainer.default_root_dir", str(tmp_path / "run"),
        "--trainer.logger", "lightning.pytorch.loggers.CSVLogger",
        "--trainer.logger.init_args.save_dir", str(tmp_path / "logs"),
        "--model.init_args.validation.num_rollouts", "2", "--model.init_args.validation.num_steps", "2",
        "--model.init_args.export_path", str(tmp_path / "export" / "sft"),
    ])  # fmt: skip
    rows = list(csv.DictReader(open(next((tmp_path / "logs").rglob("metrics.csv")))))
    val = [r for r in rows if r.get("val/psnr")]
    assert val and math.isfinite(float(val[-1]["val/psnr"]))
    assert (tmp_path / "export" / "sft.safetensors").is_file()


@pytest.mark.slow  # about 100 s on 2 shared cores: the shipped SFT model and evaluator at 32 x 32
def test_grpo_through_the_cli_on_converted_data(converted, tmp_path, capsys, monkeypatch):
    from rlwg.fit import main

    monkeypatch.chdir(tmp_path)
    config = yaml.safe_load((REPO / "configs" / "grpo_sequences.yaml").read_text())
    for cb in config["trainer"]["callbacks"]:
        if cb["class_path"].endswith("BeforeAfterTable"):
            cb["init_args"]["num_sequences"] = 1
    path = tmp_path / "grpo_small.yaml"
    path.write_text(yaml.safe_dump(config))
    cli = main([
        "--config", str(path),
        "--data.init_args.root", str(converted / "coda"),
        "--data.init_args.height", "32", "--data.init_args.width", "32",
        "--data.init_args.num_train", "2", "--data.init_args.batch_size", "2",
        "--trainer.max_steps=1", "--trainer.val_check_interval=1", "--trainer.enable_progress_bar=false",
        "--model.init_args.group_size=2", "--model.init_args.sampler.num_steps=2",
        "--model.init_args.val_group_size=1",
        "--model.init_args.sampler.noise_period=null",
    ])  # fmt: skip
    out = capsys.readouterr().out
    assert "GRPO held-out table, 1 sequences per regime" in out
    assert "seen" in out and "counterfactual" in out
    assert cli.trainer.global_step == 1
    assert (tmp_path / "runs" / "grpo_sequences" / "checkpoints" / "last.ckpt").is_file()
