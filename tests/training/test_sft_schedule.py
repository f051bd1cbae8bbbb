"""SFTModule's learning-rate schedule: constant (the paper) and cosine over steps or wall-clock seconds."""

import csv
import math
import types

import lightning as L
import pytest
import torch

from rlwg.models import ActionDiT
from rlwg.training import SFTModule
from rlwg.training.sft import ELAPSED_KEY

LR = 1e-3


def tiny(**schedule) -> SFTModule:
    """A small SFTModule with the ``schedule`` options given."""
    torch.manual_seed(0)
    model = ActionDiT(patch_size=4, dim=16, depth=1, heads=2)
    return SFTModule(model, optimizer={"lr": LR}, schedule=schedule, ema_decay=None)


def reference_lr(k: int, warmup: int, progress: float, ratio: float) -> float:
    """Independent form: warm-up ramp times ``floor + (1 - floor) cos^2(pi/2 clamp(p))``."""
    ramp = 1.0 if warmup == 0 else min(1.0, (k + 1) / warmup)
    p = max(0.0, min(1.0, progress))
    return LR * ramp * (ratio + (1 - ratio) * math.cos(math.pi / 2 * p) ** 2)


def lrs_of(module: SFTModule, n: int) -> list[float]:
    """The lr of optimizer steps 0..n-1 as the scheduler sets them (no gradients: AdamW skips)."""
    out = module.configure_optimizers()
    if isinstance(out, torch.optim.Optimizer):
        return [out.param_groups[0]["lr"]] * n
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    assert out["lr_scheduler"]["interval"] == "step"
    lrs = []
    for _ in range(n):
        lrs.append(opt.param_groups[0]["lr"])
        assert all(g["lr"] == lrs[-1] for g in opt.param_groups)
        opt.step()
        sched.step()
    return lrs


@pytest.mark.parametrize(("warmup", "ratio"), [(0, 0.02), (3, 0.1), (5, 0.0)])
def test_step_horizon_cosine_follows_the_closed_form(warmup, ratio):
    module = tiny(warmup_steps=warmup, kind="cosine", steps=10, min_lr_ratio=ratio)
    got = lrs_of(module, 16)
    want = [reference_lr(k, warmup, k / 10, ratio) for k in range(16)]
    for k in range(16):
        assert math.isclose(got[k], want[k], rel_tol=1e-12, abs_tol=1e-15), (k, got[k], want[k])
    assert math.isclose(got[10], ratio * LR, abs_tol=1e-15) and got[-1] == got[10]  # floor, then flat


@pytest.mark.parametrize("warmup", [0, 4])
def test_constant_is_the_existing_schedule(warmup):
    got = lrs_of(tiny(warmup_steps=warmup), 40)
    ramp = [LR * (k + 1) / warmup for k in range(warmup)]
    assert got[:warmup] == pytest.approx(ramp, rel=1e-12)
    assert all(lr == LR for lr in got[warmup:])
    if warmup == 0:  # as before: the bare optimizer, no scheduler
        assert isinstance(tiny().configure_optimizers(), torch.optim.Optimizer)


class FakeClock:
    def __init__(self, now: float = 1000.0):
        self.now = now

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    fake = FakeClock()
    monkeypatch.setattr("rlwg.training.common.time", types.SimpleNamespace(monotonic=fake.monotonic))
    return fake


def test_wall_clock_horizon_uses_seconds_since_the_first_training_step(clock):
    module = tiny(warmup_steps=2, kind="cosine", seconds=100.0, min_lr_ratio=0.05)
    out = module.configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    assert opt.param_groups[0]["lr"] == pytest.approx(reference_lr(0, 2, 0.0, 0.05))
    clock.now = 5000.0  # time before the first step does not count
    module.on_train_start()
    module.on_train_batch_start(None, 0)
    for k, seconds in [(1, 0.0), (2, 25.0), (3, 60.0), (4, 99.0), (5, 130.0)]:
        clock.now = 5000.0 + seconds
        module.on_train_batch_start(None, k)  # does not move the clock's start
        opt.step()
        sched.step()
        assert module.schedule_elapsed_s == seconds
        assert opt.param_groups[0]["lr"] == pytest.approx(reference_lr(k, 2, seconds / 100, 0.05), rel=1e-12)
    assert opt.param_groups[0]["lr"] == pytest.approx(0.05 * LR)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"kind": "linear"},
            r"^SFTModule: schedule.kind must be one of \('constant', 'cosine'\), got 'linear'$",
        ),
        ({"kind": "cosine", "seconds": -5.0}, "schedule.seconds must be a finite number > 0, got -5.0"),
        ({"kind": "cosine", "seconds": 0.0}, "schedule.seconds must be a finite number > 0"),
        ({"kind": "cosine", "seconds": math.inf}, "schedule.seconds must be a finite number > 0, got inf"),
        ({"kind": "cosine", "steps": 0}, "schedule.steps must be an integer >= 1, got 0"),
        ({"kind": "cosine", "steps": 2.5}, "schedule.steps must be an integer >= 1, got 2.5"),
        (
            {"kind": "cosine", "min_lr_ratio": 1.5},
            "schedule.min_lr_ratio must be a finite number >= 0 and <= 1",
        ),
        ({"kind": "cosine", "min_lr_ratio": -0.1}, "schedule.min_lr_ratio"),
        ({"kind": "cosine", "warmup_steps": -1}, "schedule.warmup_steps must be an integer >= 0, got -1"),
        ({"seconds": 60.0}, "schedule.kind is 'constant', but seconds / steps set the horizon"),
        ({"kind": "cosine", "second": 60.0}, "schedule has no option.*'second'.*seconds"),
    ],
)
def test_bad_schedule_values_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tiny(**kwargs)


class Clips(torch.utils.data.Dataset):
    def __len__(self):
        return 4

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        return {"frames": torch.rand(3, 3, 8, 8, generator=g), "actions": torch.randn(2, 6, generator=g)}


def loader():
    return torch.utils.data.DataLoader(Clips(), batch_size=2)


def trainer(tmp_path, name, **kwargs) -> L.Trainer:
    return L.Trainer(
        accelerator="cpu",
        logger=L.pytorch.loggers.CSVLogger(tmp_path, name=name),
        log_every_n_steps=1,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        **kwargs,
    )


def logged_lrs(tmp_path, name) -> dict[int, float]:
    (path,) = (tmp_path / name).rglob("metrics.csv")
    return {int(r["step"]): float(r["train/lr"]) for r in csv.DictReader(open(path)) if r.get("train/lr")}


def test_cosine_over_the_trainers_steps_and_an_infinite_horizon_errors(tmp_path):
    module = tiny(warmup_steps=2, kind="cosine", min_lr_ratio=0.1)
    trainer(tmp_path, "steps", max_steps=6, enable_checkpointing=False).fit(module, loader())
    got = logged_lrs(tmp_path, "steps")
    assert sorted(got) == list(range(6))
    for k, lr in got.items():
        assert lr == pytest.approx(reference_lr(k, 2, k / 6, 0.1), rel=1e-6)  # the CSV rounds
    with pytest.raises(ValueError, match="infinite"):
        t = trainer(tmp_path, "inf", max_steps=-1, max_time="00:00:00:30", enable_checkpointing=False)
        t.fit(tiny(kind="cosine"), loader())


class Tick(L.Callback):
    """Moves the fake clock 10 s after every training step (after the scheduler has stepped)."""

    def __init__(self, clock):
        self.clock = clock

    def on_train_batch_end(self, *args):
        self.clock.now += 10.0


def test_resumed_wall_clock_cosine_continues_from_the_checkpoints_elapsed_seconds(tmp_path, clock):
    kwargs = dict(warmup_steps=2, kind="cosine", seconds=60.0, min_lr_ratio=0.1)
    ckpt_cb = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", every_n_train_steps=4)
    trainer(tmp_path, "a", max_steps=4, callbacks=[Tick(clock), ckpt_cb]).fit(tiny(**kwargs), loader())
    (path,) = (tmp_path / "ckpt").glob("*.ckpt")
    assert torch.load(path, weights_only=False)[ELAPSED_KEY] == 40.0  # 4 steps of 10 s
    clock.now = 1e6  # a new process: its clock has nothing to do with the first one's
    resumed = tiny(**kwargs)
    trainer(tmp_path, "b", max_steps=9, callbacks=[Tick(clock)], enable_checkpointing=False).fit(
        resumed, loader(), ckpt_path=path
    )
    assert resumed.schedule_elapsed_s == 90.0
    got = {**logged_lrs(tmp_path, "a"), **logged_lrs(tmp_path, "b")}
    assert sorted(got) == list(range(9))
    # the lr of step k is set after step k - 1, when the clock reads 10 (k - 1) s
    for k, lr in got.items():
        assert lr == pytest.approx(reference_lr(k, 2, max(0, 10 * (k - 1)) / 60, 0.1), rel=1e-6), k
    assert got[8] == pytest.approx(0.1 * LR)  # without the stored seconds, step 5 would be back at lr


def test_checkpoint_hooks_round_trip_the_elapsed_seconds(clock):
    a = tiny(kind="cosine", seconds=100.0)
    a.on_train_start()
    a.on_train_batch_start(None, 0)
    clock.now += 37.5
    ckpt = {}
    a.on_save_checkpoint(ckpt)
    b = tiny(kind="cosine", seconds=100.0)
    b.on_load_checkpoint(ckpt)
    assert ckpt[ELAPSED_KEY] == 37.5 and b.schedule_elapsed_s == 37.5
    b.on_train_start()
    clock.now += 1000.0  # time between loading and the first resumed step does not count
    b.on_train_batch_start(None, 0)
    clock.now += 2.5
    assert b.schedule_elapsed_s == 40.0
    with pytest.warns(UserWarning, match="restarts at 0"):
        tiny(kind="cosine", seconds=100.0).on_load_checkpoint({})


class _SlowRecord(L.Callback):
    """Each step takes 0.1 s, rank 1 starts 0.25 s late; writes the lr each rank uses per step."""

    def __init__(self, path):
        self.path = path

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        import time

        time.sleep(0.1 + (0.25 if trainer.global_rank == 1 and trainer.global_step == 0 else 0.0))
        lr = trainer.optimizers[0].param_groups[0]["lr"]
        with open(self.path / f"rank{trainer.global_rank}.txt", "a") as f:
            f.write(f"{trainer.global_step} {lr!r}\n")


@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_wall_clock_cosine_gives_every_ddp_rank_rank_zeros_lr(tmp_path, monkeypatch):
    import socket

    with socket.socket() as s:  # a free port: an earlier test's process group may hold the default one
        s.bind(("127.0.0.1", 0))
        monkeypatch.setenv("MASTER_PORT", str(s.getsockname()[1]))
    module = tiny(kind="cosine", seconds=1.0, min_lr_ratio=0.1)
    L.Trainer(
        accelerator="cpu", devices=2, strategy="ddp_spawn", max_steps=8, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[_SlowRecord(tmp_path)],
    ).fit(module, loader())  # fmt: skip
    r0, r1 = ((tmp_path / f"rank{r}.txt").read_text().splitlines() for r in (0, 1))
    assert len(r0) == 8 and r0 == r1
    lrs = [float(line.split()[1]) for line in r0]
    assert lrs[0] == LR and lrs[-1] < 0.5 * LR  # the cosine moved within the run
