"""benchmarks/grpo_direction.py: its statistics by hand, and a step of length 0 changes nothing while a
real step changes the rollouts."""

import math

import pytest
import torch


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("grpo_direction")


def test_paired_interval_by_hand(bench):
    delta = {k: torch.tensor([[1.0, 3.0], [2.0, 4.0], [6.0, 0.0]]) for k in ("T", "logT", "R", "sum")}
    ok = torch.tensor([[True, True], [True, False], [True, True]])  # context 1 keeps one rollout
    res = bench.paired(delta, ok)["T"]
    per_ctx = torch.tensor([2.0, 2.0, 3.0])
    half = 4.303 * per_ctx.std().item() / math.sqrt(3)  # t(0.975, 2)
    assert res["mean"] == pytest.approx(7.0 / 3.0) and res["n"] == 3
    assert res["hi"] - res["mean"] == pytest.approx(half)
    none = bench.paired(delta, torch.tensor([[False, False], [True, True], [True, True]]))
    assert none["T"]["n"] == 2  # a context with no rollout readable before and after is left out


def test_directions_half_cosine_by_hand(bench):
    even = [torch.tensor([1.0, 0.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64)]
    odd = [torch.tensor([1.0, 1.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64)]
    state = {"batches": 4, "halves": {"even": {"grpo": even}, "odd": {"grpo": odd}}}
    d = bench.directions(state)["grpo"]
    assert d["half_cosine"] == pytest.approx(1 / math.sqrt(2))
    assert torch.allclose(d["vector"], torch.tensor([0.5, 0.25, 0.0], dtype=torch.float64))


def test_batches_cycle_through_the_training_pool(load_benchmark):
    """--train-contexts 8: batch b holds contexts 4b..4b+3 of the pool, modulo 8; the pool's first 4 are
    the config's 4 training contexts (what every batch used before)."""
    signal = load_benchmark("grpo_signal")
    contexts, batch_contexts = signal.contexts, signal.batch_contexts
    pool = contexts(num=8)
    assert [batch_contexts(pool, b)["index"].tolist() for b in range(3)] == [
        [0, 1, 2, 3],
        [4, 5, 6, 7],
        [0, 1, 2, 3],
    ]
    assert batch_contexts(pool, 1)["regime"] == pool["regime"][4:8]
    assert torch.equal(batch_contexts(pool, 0)["frames"], contexts()["frames"])


def test_check_zero_step_is_exact_and_a_step_moves_t(bench, tmp_path):
    """On 2 held-out contexts x 1 rollout: a step of length 0 leaves every rollout as it was (the pairing
    uses the same noise before and after), and a long step along a recorded direction moves T."""
    torch.set_num_threads(2)
    torch.manual_seed(0)
    name = "blocks.0.adaLN_modulation.1.weight"
    from rlwg.models import load_pretrained

    shape = dict(load_pretrained("sft_default").named_parameters())[name].shape
    vec = [torch.randn(shape, dtype=torch.float64)]
    config = {"world_model": "sft_default", "sde_steps": 3, "eta": None, "group_size": None}
    state = {
        "config": config,
        "batches": 2,
        "halves": {"even": {"grpo": vec}, "odd": {"grpo": [v.clone() for v in vec]}},
        "param_names": [name],
        "lr": 2.5e-5,
        "seconds": [1.0, 1.0],
        "meta": {"group_size": 4},
    }
    run = tmp_path / "run"
    run.mkdir()
    torch.save(state, run / "state.pt")
    args = [str(run), "--contexts", "2", "--rollouts", "1", "--threads", "2", "--sizes", "0", "2000"]
    report = bench.main(["check", *args])["runs"]["run"]
    zero, far = report["rows"]
    assert zero["adam_steps"] == 0 and far["adam_steps"] == 2000
    assert all(zero["grpo"][k]["mean"] == 0.0 and zero["grpo"][k]["hi"] == 0.0 for k in ("T", "R", "sum"))
    assert far["grpo"]["T"]["mean"] != 0.0  # the step reached the rollouts
    assert report["half_cosine"]["grpo"] == pytest.approx(1.0)
    before = report["before"]  # log T's mean is finite and below log of T's mean (Jensen)
    assert math.isfinite(before["logT"]) and before["logT"] <= math.log(before["T"])
