"""benchmarks/grpo_throughput.py: the paths it builds and the figures it derives (the GPU run is its own)."""

import pytest


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("grpo_throughput")


def test_paths_differ_only_in_the_fast_path_options(bench):
    today = bench.cli_args("grounding", "today", "cuda", 5, 2)
    fast = bench.cli_args("grounding", "fast", "cuda", 5, 2)
    assert "--model.init_args.sampler.batch_size=1" in today
    assert "--model.init_args.update.micro_batch_size=8" in today
    assert "--data.init_args.context_only=true" in fast and "--model.init_args.compile_blocks=true" in fast
    common = set(today) & set(fast)
    assert "--data.init_args.batch_size=16" in common and "--model.init_args.sampler.num_steps=10" in common
    big = bench.cli_args("grounding512", "today", "cuda", 5, 2)  # 64 contexts x G 8, otherwise the same
    assert "--data.init_args.batch_size=64" in big and "--data.init_args.batch_size=16" not in big
    assert set(big) - {"--data.init_args.batch_size=64"} == set(today) - {"--data.init_args.batch_size=16"}
    cpu = bench.cli_args("demo", "fast", "cpu", 3, 0)
    assert "--model.init_args.compile_blocks=true" not in cpu and "--trainer.precision=32-true" in cpu
    with pytest.raises(ValueError, match="unknown path"):
        bench.cli_args("demo", "slow", "cpu", 3, 0)


def test_the_paths_build_through_the_library_cli(bench):
    """Both paths' argument lists are accepted by rlwg.fit's own CLI and set what they say."""
    from rlwg.fit import build_cli

    for path, want in (("today", 1), ("fast", None)):
        cli = build_cli(bench.cli_args("demo", path, "cpu", 2, 0))
        assert cli.model.options.sampler.batch_size == want
        assert cli.datamodule.options["context_only"] is (path == "fast")


def test_fast_eval_is_the_fast_path_with_the_evaluator_options(bench):
    """fast_eval differs from fast only in evaluator_inference, which reaches the module's evaluator."""
    import dataclasses

    import torch

    from rlwg.fit import build_cli

    fast = bench.cli_args("grounding", "fast", "cuda", 5, 2)
    fast_eval = bench.cli_args("grounding", "fast_eval", "cuda", 5, 2)
    assert set(fast) ^ set(fast_eval) == {
        "--model.init_args.evaluator_inference=null",
        "--model.init_args.evaluator_inference="
        '{"channels_last": true, "compile_net": true, "compile_refine": true}',
    }
    plain = build_cli(bench.cli_args("demo", "fast", "cpu", 2, 0)).model.geometry_evaluator
    assert plain.inference == type(plain.inference)()
    evaluator = build_cli(bench.cli_args("demo", "fast_eval", "cpu", 2, 0)).model.geometry_evaluator
    assert evaluator.inference.channels_last and evaluator.inference.compile_refine
    assert evaluator.inference.compile_net and evaluator.inference.precision == "ambient"
    assert evaluator.encoder.s1[0].weight.is_contiguous(memory_format=torch.channels_last)
    graphed = build_cli(bench.cli_args("demo", "fast_graph", "cpu", 2, 0)).model.geometry_evaluator
    assert graphed.inference == dataclasses.replace(evaluator.inference, cuda_graph=True)


def test_rates_and_table_from_a_measured_result(bench):
    r = {
        "path": "fast",
        "size": "demo",
        "rollouts_per_iteration": 16,
        "rollouts_per_s": 2.0,
        "median_s": {
            "iteration_s": 7.0,
            "data": 1.0,
            "sample": 3.0,
            "evaluate": 1.0,
            "rewards": 0.0,
            "update": 3.0,
        },
        "flops": {"sample": 3e12, "update": 6e12, "evaluate": 1e12, "iteration": 10e12},
        "peak_rss_gb": 1.5,
    }
    bench.add_rates(r, 1e12)
    assert r["floor_s"] == pytest.approx(10.0)
    assert r["mfu"]["sample"] == pytest.approx(1.0) and r["mfu"]["update"] == pytest.approx(2.0)
    assert r["mfu"]["iteration"] == pytest.approx(10e12 / (8.0 * 1e12))
    today = dict(r, path="today", rollouts_per_s=1.0, mfu=r["mfu"], floor_s=r["floor_s"])
    text = bench.table([today, r], {"dtype": "float32", "flops_per_s": 1e12}, "test CPU")
    assert "| fast | demo | 16 | 2.0 |" in text and "fast / today rollouts/s: 2.00x" in text
