"""``CosmosActionWorldModel``'s block options: partial activation checkpointing and compiled blocks.

References: the plain fp32 model (no checkpointing, eager) for outputs and gradients; per-block call
counts for which blocks are recomputed; a plain model's state dict and ``save_pretrained`` files.
Compilation through inductor on the CPU takes tens of seconds, so the fast tests compile with the
``aot_eager`` backend (the same Dynamo capture and autograd graph, no code generation) and one slow
test runs the real ``torch.compile`` defaults.
"""

from __future__ import annotations

import copy

import pytest
import torch

pytest.importorskip("diffusers")

import rlwg.models.cosmos as cosmos  # noqa: E402
from rlwg.models.cosmos import CosmosActionWorldModel  # noqa: E402

B, LATENT = 2, (16, 4, 8, 8)


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    x_t = torch.randn(B, *LATENT, generator=g)
    sigma = torch.rand(B, LATENT[1], generator=g)
    context = torch.randn(B, LATENT[0], 1, *LATENT[2:], generator=g)
    actions = torch.randn(B, 12, 6, generator=g)
    return x_t, sigma, context, actions


def _out_and_grads(model, inputs):
    """Output ``(B, C, T', h, w)`` and the gradients (by name) of a fixed scalar loss of it."""
    model.zero_grad(set_to_none=True)
    out = model(*inputs)
    weight = torch.linspace(-1.0, 1.0, out.numel()).view_as(out)
    (out * weight).sum().backward()
    named = ((n.replace("._checkpoint_wrapped_module", ""), p) for n, p in model.named_parameters())
    return out.detach(), {n: p.grad.clone() for n, p in named if p.grad is not None}


def _assert_close_grads(got, expected, rtol):
    assert got.keys() == expected.keys() and expected
    for name, e in expected.items():
        scale = float(e.abs().max())
        err = float((got[name] - e).abs().max())
        assert err <= rtol * max(scale, 1e-6), (name, err, scale)


@pytest.fixture
def plain():
    torch.manual_seed(3)
    return CosmosActionWorldModel("cosmos_tiny").train()


@pytest.fixture
def aot_eager(monkeypatch):
    """Compiled blocks through Dynamo + AOTAutograd without inductor's code generation (seconds)."""
    torch._dynamo.reset()
    fn = torch.compile(cosmos.ZeroTextCosmosBlock.block_forward, backend="aot_eager", dynamic=False)
    monkeypatch.setattr(cosmos, "_compiled_block_forward", lambda: fn)
    yield
    torch._dynamo.reset()


def _variant(plain, **options):
    model = copy.deepcopy(plain)
    model.gradient_checkpointing = options.pop("gradient_checkpointing", True)
    model.configure_blocks(**options)
    return model


def test_defaults_are_unchanged():
    model = CosmosActionWorldModel("cosmos_tiny")
    assert (model.gradient_checkpointing, model.checkpoint_blocks, model.compile_blocks) == (
        False,
        None,
        False,
    )
    model = CosmosActionWorldModel("cosmos_tiny", gradient_checkpointing=True, checkpoint_blocks=1)
    assert (model.gradient_checkpointing, model.checkpoint_blocks, model.compile_blocks) == (True, 1, False)


@pytest.mark.parametrize("checkpoint_blocks", [None, 0, 1, 2])
def test_partial_checkpointing_gradients_equal_plain_fp32(plain, checkpoint_blocks):
    inputs = _inputs(1)
    ref_out, ref_grads = _out_and_grads(plain, inputs)
    model = _variant(plain, checkpoint_blocks=checkpoint_blocks)
    out, grads = _out_and_grads(model, inputs)
    torch.testing.assert_close(out, ref_out, rtol=1e-6, atol=1e-6)
    _assert_close_grads(grads, ref_grads, rtol=1e-5)


@pytest.mark.parametrize(
    "checkpoint_blocks, expected", [(None, [2, 2]), (0, [1, 1]), (1, [2, 1]), (2, [2, 2])]
)
def test_only_the_first_blocks_are_recomputed(plain, checkpoint_blocks, expected):
    """Forward calls per block over one forward + backward: 2 where backward recomputes the block."""
    model = _variant(plain, checkpoint_blocks=checkpoint_blocks)
    calls = [0] * len(model.blocks)
    for i, block in enumerate(model.blocks):
        block.register_forward_pre_hook(
            lambda *_, i=i: calls.__setitem__(i, calls[i] + 1)
        )  # recompute stops early
    model(*_inputs(2)).square().mean().backward()
    assert calls == expected
    calls[:] = [0, 0]
    with torch.no_grad():  # no recompute without grad (the rollout)
        model(*_inputs(2))
    assert calls == [1, 1]
    model.gradient_checkpointing = False  # checkpoint_blocks has no effect then
    calls[:] = [0, 0]
    model(*_inputs(2)).sum().backward()
    assert calls == [1, 1]


@pytest.mark.parametrize("checkpoint_blocks", [0, 1, None])
def test_compiled_blocks_gradients_equal_plain_fp32(plain, aot_eager, checkpoint_blocks):
    from torch._dynamo.utils import counters

    counters.clear()
    inputs = _inputs(4)
    ref_out, ref_grads = _out_and_grads(plain, inputs)
    model = _variant(plain, checkpoint_blocks=checkpoint_blocks, compile_blocks=True)
    out, grads = _out_and_grads(model, inputs)
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-5)
    _assert_close_grads(grads, ref_grads, rtol=1e-5)
    assert counters["stats"]["unique_graphs"] == 1  # both blocks (and the recomputes) share one graph
    assert not counters["graph_break"]
    with torch.no_grad():  # the rollout's forward, compiled too
        torch.testing.assert_close(model(*_inputs(5)), plain(*_inputs(5)), rtol=1e-5, atol=1e-5)


def test_compiled_blocks_keep_state_dict_and_save_pretrained(plain, aot_eager, tmp_path):
    """No ``_orig_mod.`` or wrapper keys; the saved folder equals a plain model's, byte for byte; a
    model loaded with ``compile_blocks=True`` computes the plain model's output."""
    model = _variant(plain, compile_blocks=True)
    inputs = _inputs(6)
    with torch.no_grad():
        model(*inputs)  # compiled once
    assert list(model.state_dict()) == list(plain.state_dict())
    assert not any("_orig_mod" in k or "wrapped" in k for k in model.state_dict())
    assert all(type(b) is cosmos.ZeroTextCosmosBlock for b in model.blocks)
    plain.save_pretrained(tmp_path / "plain")
    model.save_pretrained(tmp_path / "compiled")
    files = sorted(p.relative_to(tmp_path / "plain") for p in (tmp_path / "plain").rglob("*") if p.is_file())
    assert files and files == sorted(
        p.relative_to(tmp_path / "compiled") for p in (tmp_path / "compiled").rglob("*") if p.is_file()
    )
    for f in files:
        assert (tmp_path / "plain" / f).read_bytes() == (tmp_path / "compiled" / f).read_bytes(), f
    loaded = CosmosActionWorldModel.from_pretrained(tmp_path / "compiled", compile_blocks=True).eval()
    assert loaded.compile_blocks is True
    with torch.no_grad():
        torch.testing.assert_close(loaded(*inputs), plain.eval()(*inputs), rtol=1e-5, atol=1e-5)


def test_deepcopy_of_a_compiled_model_runs_its_own_weights(plain, aot_eager):
    """GRPO's frozen reference is ``copy.deepcopy(world_model)``: the copy must not reach the original."""
    model = _variant(plain, compile_blocks=True).eval()
    inputs = _inputs(7)
    with torch.no_grad():
        before = model(*inputs)
        ref = copy.deepcopy(model)
        for p in ref.blocks.parameters():
            p.mul_(0.5)
        assert ref.compile_blocks is True
        torch.testing.assert_close(model(*inputs), before)
        plain_ref = _variant(plain, compile_blocks=False).eval()
        plain_ref.load_state_dict(ref.state_dict())
        torch.testing.assert_close(ref(*inputs), plain_ref(*inputs), rtol=1e-5, atol=1e-5)


def test_compiled_blocks_under_checkpoint_wrapper(plain, aot_eager):
    """GRPOModule's ``activation_checkpointing`` wraps ``model.blocks`` in place; compiled blocks inside."""
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import checkpoint_wrapper

    inputs = _inputs(8)
    ref_out, ref_grads = _out_and_grads(plain, inputs)
    model = _variant(plain, gradient_checkpointing=False, compile_blocks=True)
    for i, block in enumerate(model.blocks):
        model.blocks[i] = checkpoint_wrapper(block)
    out, grads = _out_and_grads(model, inputs)
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-5)
    _assert_close_grads(grads, ref_grads, rtol=1e-5)
    assert list(model.state_dict()) == list(plain.state_dict())


def test_compiled_blocks_under_fsdp2_fully_shard(plain, aot_eager):
    """GRPOModule's ``configure_model`` shards each of ``model.blocks`` and then the model (FSDP2), after the
    world model was built with its options: the sharded blocks stay ``ZeroTextCosmosBlock``s, FSDP's hooks
    run around the compiled computation, and outputs and (full) gradients equal the plain model's. One
    process, gloo, on the CPU."""
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    if dist.is_initialized():
        pytest.skip("a process group is already running")
    inputs = _inputs(10)
    ref_out, ref_grads = _out_and_grads(plain, inputs)
    dist.init_process_group("gloo", store=dist.HashStore(), rank=0, world_size=1)
    try:
        model = CosmosActionWorldModel("cosmos_tiny", gradient_checkpointing=True, checkpoint_blocks=1)
        model.load_state_dict(plain.state_dict())
        model.configure_blocks(compile_blocks=True)
        mesh = init_device_mesh("cpu", (1,))
        for block in model.blocks:
            fully_shard(block, mesh=mesh)
        fully_shard(model, mesh=mesh)
        assert all(isinstance(b, cosmos.ZeroTextCosmosBlock) for b in model.blocks)
        assert type(model.blocks[0]).__name__.startswith("FSDP")
        out, grads = _out_and_grads(model, inputs)
        grads = {n: g.full_tensor() for n, g in grads.items()}
        assert list(model.state_dict()) == list(plain.state_dict())
    finally:
        dist.destroy_process_group()
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-5)
    _assert_close_grads(grads, ref_grads, rtol=1e-5)


def test_bad_block_options_raise(plain):
    for bad in (-1, 3, True, 1.5, "1"):
        with pytest.raises(
            ValueError, match=r"checkpoint_blocks must be None \(all 2 blocks\) or an int in \[0, 2\]"
        ):
            plain.configure_blocks(checkpoint_blocks=bad)
        with pytest.raises(ValueError, match="checkpoint_blocks must be"):
            CosmosActionWorldModel("cosmos_tiny", checkpoint_blocks=bad)
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="compile_blocks must be True or False"):
            plain.configure_blocks(compile_blocks=bad)
    assert (plain.checkpoint_blocks, plain.compile_blocks) == (None, False)  # unchanged by the failures
    plain.configure_blocks(checkpoint_blocks=1)
    plain.configure_blocks(compile_blocks=True)  # one option at a time keeps the other
    assert (plain.checkpoint_blocks, plain.compile_blocks) == (1, True)


@pytest.mark.slow
def test_inductor_compiled_blocks_match_eager(plain):
    """The real ``torch.compile`` (inductor, ``dynamic=False``). Slow: 10-25 s of CPU code generation for
    the block's forward and backward on 2 shared cores. Inductor fuses and reorders fp32 reductions,
    hence the looser tolerance than the ``aot_eager`` tests."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    inputs = _inputs(9)
    ref_out, ref_grads = _out_and_grads(plain, inputs)
    model = _variant(plain, checkpoint_blocks=1, compile_blocks=True)
    out, grads = _out_and_grads(model, inputs)
    torch.testing.assert_close(out, ref_out, rtol=1e-4, atol=1e-4)
    _assert_close_grads(grads, ref_grads, rtol=1e-3)
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"]
    torch._dynamo.reset()


def test_config_fast_setting_names_real_options():
    """The commented "fast" lines of configs/cosmos_tiny.yaml, uncommented, are valid YAML whose keys are
    constructor options of the world model and the GRPO module, and jsonargparse accepts the values."""
    import inspect
    import re
    from pathlib import Path

    import yaml

    jsonargparse = pytest.importorskip("jsonargparse")
    grpo = pytest.importorskip("rlwg.training.grpo")
    path = Path(__file__).resolve().parents[2] / "configs" / "cosmos_tiny.yaml"
    lines = path.read_text().splitlines()
    fast = [i for i, line in enumerate(lines) if re.match(r"^\s*# \w+: .*# fast:", line)]
    assert len(fast) == 4
    for i in fast:
        lines[i] = lines[i].replace("# ", "", 1)
    config = yaml.safe_load("\n".join(lines))
    module_args = config["model"]["init_args"]
    model_args = module_args["world_model"]["init_args"]
    assert model_args["compile_blocks"] is True and module_args["update"]["micro_batch_size"] == 2
    for cls, args in ((CosmosActionWorldModel, model_args), (grpo.GRPOModule, module_args)):
        assert set(args) <= set(inspect.signature(cls.__init__).parameters), cls
    from rlwg.training.grpo_options import UpdateOptions

    UpdateOptions(**module_args["update"])  # the fast update option is a real field
    parser = jsonargparse.ArgumentParser()
    parser.add_class_arguments(CosmosActionWorldModel, "wm")
    parsed = parser.parse_args(
        ["--wm.preset=cosmos_tiny", "--wm.compile_blocks=true", "--wm.checkpoint_blocks=1"]
    )
    assert parsed.wm.compile_blocks is True and parsed.wm.checkpoint_blocks == 1
