"""EvaluatorModule(init_weights=...): continuing TinyGeometryNet training from an export.

The loaded parameters are compared with the file read independently (safetensors) and with the fp32
net it was written from (to fp16 rounding); the export's totals are checked by hand-summing the
per-run figures of a chain of tiny fits. The learning rate (SFT's schedule) against its closed form."""

import csv
import hashlib
import json
import math
import types

import lightning as L
import pytest
import torch
from safetensors.torch import load_file

from rlwg.data.synthetic import EvaluatorDataModule
from rlwg.evaluators.tiny_geometry import WEIGHTS_DIR, TinyGeometryNet, save_pretrained
from rlwg.training.evaluator import EvaluatorModule

TINY = {"dim": 32, "depth": 2, "heads": 2, "widths": [8, 8, 16], "image_size": 32}


@pytest.fixture(autouse=True)
def _keep_matmul_precision():
    """on_fit_start switches the process-wide matmul precision: restore it for the other tests."""
    before = torch.get_float32_matmul_precision()
    yield
    torch.set_float32_matmul_precision(before)


def _export(directory, extra=None, seed=0):
    """A tiny random net written as ``directory/w.safetensors`` + json; returns (fp32 net, path)."""
    torch.manual_seed(seed)
    net = TinyGeometryNet(**TINY)
    with torch.no_grad():  # non-trivial values in every tensor (the zero-initialised pose head too)
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return net, save_pretrained(net, "w", directory, extra)


def test_init_loads_the_exported_weights_and_takes_its_architecture(tmp_path):
    net, path = _export(tmp_path)
    module = EvaluatorModule(init_weights=str(path))  # net left at None: the export's config
    assert module.net.config == net.config
    file = load_file(str(path))
    state = module.net.state_dict()
    assert set(state) == set(file)
    for k, v in file.items():
        assert v.dtype == torch.float16 and state[k].dtype == torch.float32
        assert torch.equal(state[k].double(), v.double()), k  # fp16 -> fp32 is exact
        ref = net.state_dict()[k].double()
        assert torch.allclose(state[k].double(), ref, rtol=1e-3, atol=1e-4), k  # fp16 rounding only
    assert module.net.training and all(p.requires_grad for p in module.net.parameters())
    # the stem of the path and a matching explicit net config give the same weights
    again = EvaluatorModule(net=dict(TINY), init_weights=str(tmp_path / "w"))
    assert all(torch.equal(a, b) for a, b in zip(again.net.state_dict().values(), state.values()))


def test_init_by_shipped_name_loads_the_shipped_file():
    module = EvaluatorModule(init_weights="tiny_geometry")
    file = load_file(str(WEIGHTS_DIR / "tiny_geometry.safetensors"))
    meta = json.loads((WEIGHTS_DIR / "tiny_geometry.json").read_text())
    state = module.net.state_dict()
    assert module.net.config.dim == meta["config"]["dim"] and set(state) == set(file)
    assert all(torch.equal(state[k].double(), v.double()) for k, v in file.items())
    assert module._init_info["previous"]["trained_steps"] == meta["trained_steps"]


def test_a_mismatched_net_config_raises_naming_the_keys(tmp_path):
    _, path = _export(tmp_path)
    with pytest.raises(ValueError, match=r"dim \(net 48, export 32\)") as err:
        EvaluatorModule(net={**TINY, "dim": 48, "heads": 4}, init_weights=str(path))
    assert "heads" in str(err.value) and str(path.with_suffix(".json")) in str(err.value)
    assert "widths" not in str(err.value) and "depth (" not in str(err.value)
    with pytest.raises(ValueError, match="image_size"):  # a key left out of `net` takes its default (64)
        EvaluatorModule(net={k: v for k, v in TINY.items() if k != "image_size"}, init_weights=str(path))


def test_a_missing_file_raises_naming_the_path(tmp_path):
    missing = tmp_path / "nothing.safetensors"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        EvaluatorModule(init_weights=str(missing))
    with pytest.raises(FileNotFoundError, match="no_such_name.safetensors"):
        EvaluatorModule(init_weights="no_such_name")
    _, path = _export(tmp_path)
    path.with_suffix(".json").unlink()  # the weights without their json
    with pytest.raises(FileNotFoundError, match=str(path.with_suffix(".json"))):
        EvaluatorModule(init_weights=str(path))


def _fit(export_dir, steps, init_weights=None):
    """``steps`` optimizer steps on 32 x 32, 5-frame clips; returns the export's json."""
    module = EvaluatorModule(
        net=None if init_weights else dict(TINY),
        init_weights=init_weights,
        schedule={"warmup_steps": 1},
        export_path=str(export_dir / "w"),
    )
    data = EvaluatorDataModule(
        regimes=("seen",), num_train=4, num_val=1, height=32, width=32, num_frames=5, batch_size=2
    )
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        num_sanity_val_steps=0,
    )
    trainer.fit(module, datamodule=data)
    return json.loads((export_dir / "w.json").read_text())


def test_export_metadata_adds_up_over_a_chain_of_runs(tmp_path):
    scratch = _fit(tmp_path / "scratch", 1)  # from scratch: the totals are this run's
    assert scratch["init_weights"] is None and scratch["trained_steps"] == 1
    assert scratch["cumulative"] == {
        "trained_steps": 1,
        "train_seconds": scratch["train_seconds"],
        "clips_seen": scratch["clips_seen"],
        "runs": 1,
    }

    # an export written before totals existed (like the session-4 weights): its own figures count
    _, path0 = _export(tmp_path / "e0", {"trained_steps": 100, "train_seconds": 50.0, "clips_seen": 400})
    m1 = _fit(tmp_path / "e1", 2, init_weights=str(path0))
    assert m1["trained_steps"] == 2 and m1["clips_seen"] == 4  # 2 steps of 2 clips, no replay
    info = m1["init_weights"]
    assert info["source"] == str(path0) and info["path"] == str(path0.resolve())
    assert info["sha256"] == hashlib.sha256(path0.read_bytes()).hexdigest()
    assert m1["cumulative"]["trained_steps"] == 102 and m1["cumulative"]["clips_seen"] == 404
    assert m1["cumulative"]["train_seconds"] == pytest.approx(50.0 + m1["train_seconds"])
    assert m1["cumulative"]["runs"] == 2
    assert m1["config"] == json.loads(path0.with_suffix(".json").read_text())["config"]

    # continuing the continuation: the previous export's cumulative totals, not its own run's
    path1 = tmp_path / "e1" / "w.safetensors"
    m2 = _fit(tmp_path / "e2", 1, init_weights=str(path1))
    assert m2["init_weights"]["previous"] == m1["cumulative"]
    assert m2["cumulative"]["trained_steps"] == 102 + 1
    assert m2["cumulative"]["clips_seen"] == 404 + m2["clips_seen"]
    assert m2["cumulative"]["train_seconds"] == pytest.approx(
        50.0 + m1["train_seconds"] + m2["train_seconds"]
    )
    assert m2["cumulative"]["runs"] == 3


def _reference_lr(lr, k, warmup, progress):
    """Warm-up ramp times ``0.02 + 0.98 cos^2(pi/2 clamp(progress))`` (a cosine from lr to 2% of it)."""
    return lr * min(1.0, (k + 1) / warmup) * (0.02 + 0.98 * math.cos(math.pi / 2 * min(1.0, progress)) ** 2)


def test_learning_rate_warms_up_then_follows_a_cosine_over_the_trainers_steps(tmp_path):
    module = EvaluatorModule(net=dict(TINY), optimizer={"lr": 2e-3}, schedule={"warmup_steps": 3})
    data = EvaluatorDataModule(
        regimes=("seen",), num_train=4, height=32, width=32, num_frames=5, batch_size=2
    )
    L.Trainer(
        accelerator="cpu",
        max_steps=5,
        logger=L.pytorch.loggers.CSVLogger(tmp_path, name="lr"),
        log_every_n_steps=1,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        num_sanity_val_steps=0,
    ).fit(module, datamodule=data)
    (path,) = tmp_path.rglob("metrics.csv")
    got = {int(r["step"]): float(r["train/lr"]) for r in csv.DictReader(open(path)) if r.get("train/lr")}
    assert sorted(got) == list(range(5))
    for k, lr in got.items():
        assert lr == pytest.approx(_reference_lr(2e-3, k, 3, k / 5), rel=1e-6), k  # the CSV rounds


def test_learning_rate_over_wall_clock_seconds_counts_from_the_first_step(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr("rlwg.training.common.time", types.SimpleNamespace(monotonic=lambda: now[0]))
    module = EvaluatorModule(
        net=dict(TINY), optimizer={"lr": 1e-3}, schedule={"warmup_steps": 2, "seconds": 50.0}
    )
    out = module.configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    assert [g["lr"] for g in opt.param_groups] == [_reference_lr(1e-3, 0, 2, 0.0)] * 2
    now[0] = 3000.0  # time before the first step does not count
    module.on_train_batch_start(None, 0)
    for k, seconds in [(1, 5.0), (2, 20.0), (3, 49.0), (4, 80.0)]:
        now[0] = 3000.0 + seconds
        opt.step()
        sched.step()
        assert opt.param_groups[0]["lr"] == pytest.approx(_reference_lr(1e-3, k, 2, seconds / 50), rel=1e-12)
    assert module.schedule.clock.elapsed == 80.0
