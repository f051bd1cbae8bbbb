"""Two CPU processes (gloo DDP) run the same two GRPO iterations as one process with the same global batch."""

import copy
import json
import socket

import lightning as L
import pytest
import torch
from test_grpo_module import Contexts, _fit_toy_flow, _module
from torch.utils.data import DataLoader


class _RecordRewards(L.Callback):
    def __init__(self, path):
        self.path = path

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        record = {
            "step": trainer.global_step,
            "rank": trainer.global_rank,
            "index": batch["index"].tolist(),
            "rewards": pl_module.last_scores["toy_light"].tolist(),
        }
        with open(f"{self.path}/rank{trainer.global_rank}.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")


def _fit(module, devices, batch_size, tmp_path):
    trainer = L.Trainer(
        accelerator="cpu",
        devices=devices,
        strategy="ddp_spawn" if devices > 1 else "auto",
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[_RecordRewards(tmp_path)],
    )
    trainer.fit(module, DataLoader(Contexts(4), batch_size=batch_size, shuffle=False))
    return module


def _read(path):
    out = {}
    for file in path.glob("rank*.jsonl"):
        for line in file.read_text().splitlines():
            r = json.loads(line)
            for i, reward in zip(r["index"], torch.tensor(r["rewards"]).view(len(r["index"]), -1).tolist()):
                out[(r["step"], i)] = reward
    return out


@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_two_process_gloo_matches_one_process(tmp_path, monkeypatch):
    with socket.socket() as s:  # a free port: an earlier test's process group may hold the default one
        s.bind(("127.0.0.1", 0))
        monkeypatch.setenv("MASTER_PORT", str(s.getsockname()[1]))
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    torch.manual_seed(0)
    flow = _fit_toy_flow(iters=150)
    kwargs = dict(group_size=4, update={"kl_beta": 0.1, "lr": 0.001}, sampler={"num_steps": 4})
    one_dir, two_dir = tmp_path / "one", tmp_path / "two"
    one_dir.mkdir()
    two_dir.mkdir()
    one = _fit(_module(copy.deepcopy(flow), **kwargs), 1, 2, one_dir)
    two = _fit(_module(copy.deepcopy(flow), **kwargs), 2, 1, two_dir)
    rewards_one, rewards_two = _read(one_dir), _read(two_dir)
    assert sorted(rewards_one) == sorted(rewards_two) == [(1, 0), (1, 1), (2, 2), (2, 3)]
    for key in rewards_one:
        torch.testing.assert_close(
            torch.tensor(rewards_two[key]), torch.tensor(rewards_one[key]), rtol=1e-5, atol=1e-6
        )
    start = list(flow.parameters())
    for p1, p2, p0 in zip(one.world_model.parameters(), two.world_model.parameters(), start):
        assert not torch.equal(p1, p0)
        torch.testing.assert_close(p2, p1, rtol=1e-4, atol=1e-6)
