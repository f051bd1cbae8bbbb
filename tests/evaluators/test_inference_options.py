"""``TinyGeometryNet.configure_inference``: the layouts and precisions of the frozen evaluator's call agree
with its plain fp32 reading, and bad options are refused by name."""

import pytest
import torch

from rlwg.evaluators.tiny_geometry import InferenceOptions, TinyGeometryNet


def _net():
    torch.manual_seed(0)
    net = TinyGeometryNet(dim=32, depth=2, heads=2, widths=(8, 16, 32), image_size=32, refine_iters=(2, 2))
    with torch.no_grad():
        net.pose_head[-1].weight.normal_(0, 0.05)  # away from the zero init, so poses differ per frame
    return net.eval()


def _video():
    g = torch.Generator().manual_seed(1)
    base = torch.rand(2, 1, 3, 32, 32, generator=g)
    shifts = [torch.roll(base, shifts=(k, k), dims=(-2, -1)) for k in range(4)]  # a textured pan
    return torch.cat(shifts, 1)  # (2, 4, 3, 32, 32)


def test_ambient_on_the_cpu_is_fp32_and_channels_last_agrees():
    net, video = _net(), _video()
    plain = net(video)
    fp32 = net.configure_inference(precision="fp32")(video)
    assert torch.equal(plain.t, fp32.t) and torch.equal(plain.R, fp32.R)
    cl = net.configure_inference(precision="fp32", channels_last=True)(video)
    assert net.encoder.s1[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(cl.t, plain.t, atol=1e-4) and torch.allclose(cl.R, plain.R, atol=1e-4)
    assert torch.equal(cl.valid, plain.valid)
    net.configure_inference(InferenceOptions())  # back to the default layout
    assert net.encoder.s1[0].weight.is_contiguous()
    assert torch.equal(net(video).t, plain.t)


def test_bf16_trunk_keeps_fp32_heads_and_close_poses():
    net, video = _net(), _video()
    ref = net(video)
    est = net.configure_inference(precision="bf16")(video)
    assert est.t.dtype == torch.float32 and est.depth.dtype == torch.float32
    assert not torch.equal(est.t, ref.t)  # the trunk did run in bf16
    assert (est.t - ref.t).abs().max() < 0.05 * ref.t.abs().max().clamp_min(1e-3) + 1e-3


def test_fp32_forced_inside_an_autocast_region():
    net, video = _net(), _video()
    ref = net(video)
    net.configure_inference(precision="fp32")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        est = net(video)
    assert torch.equal(est.t, ref.t)


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"precision": "fp16"}, "precision must be one of"),
        ({"channels_last": 1}, "channels_last must be True or False"),
    ],
)
def test_bad_options_are_named(fields, match):
    with pytest.raises(ValueError, match=match):
        InferenceOptions(**fields)


def test_parallel_pairs_reads_true_renders_as_the_sequential_refinement_does():
    """All pairs at once, scales chained after: on true renders of the synthetic world the shipped
    evaluator's poses and depth scales agree with the pair-by-pair refinement (to 1e-3 m, 1e-3 rad)."""
    from rlwg.data.synthetic import sample_sequence
    from rlwg.evaluators.tiny_geometry import load_pretrained

    video = torch.stack([sample_sequence("seen", "eval", i, num_frames=5)["frames"] for i in range(2)])
    net = load_pretrained()
    seq = net(video)
    par = net.configure_inference(parallel_pairs=True)(video)
    assert (par.t - seq.t).abs().max() < 1e-3 and (par.R - seq.R).abs().max() < 1e-3
    finite = seq.depth.isfinite() & par.depth.isfinite()
    assert torch.equal(seq.depth.isfinite(), par.depth.isfinite())
    assert ((par.depth - seq.depth)[finite].abs() / seq.depth[finite]).max() < 1e-3


def test_cuda_graph_is_ignored_off_cuda():
    net, video = _net(), _video()
    ref = net(video)
    est = net.configure_inference(cuda_graph=True)(video)
    assert torch.equal(est.t, ref.t) and torch.equal(est.R, ref.R) and torch.equal(est.valid, ref.valid)
    assert net._graphs == {}  # nothing captured on the CPU
    with pytest.raises(ValueError, match="cuda_graph must be True or False"):
        InferenceOptions(cuda_graph="yes")


@pytest.mark.gpu
@pytest.mark.parametrize("compile_refine", [False, True])
def test_cuda_graph_replays_what_the_eager_call_computes(compile_refine):
    """The captured geometry gives the eager readings of the shipped evaluator for two different batches
    of one shape (the second a replay on new inputs), and a new shape gets its own graph."""
    from rlwg.data.synthetic import sample_sequence
    from rlwg.evaluators.tiny_geometry import load_pretrained

    frames = [sample_sequence("seen", "eval", i, num_frames=13)["frames"] for i in range(6)]
    a, b = torch.stack(frames[:3]).cuda(), torch.stack(frames[3:]).cuda()
    noisy = (b + 0.05 * torch.randn_like(b)).clamp(0, 1)  # a model-like video: not the true render
    net = load_pretrained().cuda().configure_inference(precision="fp32", compile_refine=compile_refine)
    eager = [net(v) for v in (a, b, noisy, a[:2])]
    net.configure_inference(precision="fp32", compile_refine=compile_refine, cuda_graph=True)
    graphed = [net(v) for v in (a, b, noisy, a[:2])]
    assert sum(g is not None for g in net._graphs.values()) == 2  # (3, ...) and (2, ...)
    for e, g in zip(eager, graphed):
        assert torch.allclose(g.t, e.t, atol=1e-5) and torch.allclose(g.R, e.R, atol=1e-5)
        assert torch.equal(g.valid, e.valid)
        assert torch.equal(g.depth.isfinite(), e.depth.isfinite())
