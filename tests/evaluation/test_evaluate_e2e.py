"""End to end: ``python -m rlwg.evaluate`` on a tiny world and a tiny model writes every file, resumes to
the same outcome as an uninterrupted run, and is deterministic in its seed."""

import csv
import json
import math

import pytest
import torch

import rlwg.evaluate as evaluate_cli
from rlwg.data.regime_source import REGIMES
from rlwg.evaluation.regimes import synthetic_sources
from rlwg.evaluation.store import ResultStore
from rlwg.evaluators.tiny_geometry import TinyGeometryNet
from rlwg.models import ActionDiT_CPU, save_pretrained

H = W = 32
FRAMES = 5


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The synthetic world's three regimes, small (the CLI's sources, shrunk and cached for speed)."""
    cache = tmp_path_factory.mktemp("renders")
    return synthetic_sources(REGIMES, "mirror", 2, height=H, width=W, num_frames=FRAMES, cache_dir=cache)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    kwargs = dict(dim=32, depth=1, heads=2, adaln_rank=8, patch_size=8)
    model = ActionDiT_CPU(**kwargs)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # away from the zero init, so the tiny model's rollouts move and differ
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    path, _ = save_pretrained(model, tmp_path_factory.mktemp("w") / "tiny")
    return path


def _evaluator():
    """A small randomly initialised TinyGeometryNet: it reads pixels, so copy-x0 and the truth differ."""
    torch.manual_seed(3)
    net = TinyGeometryNet(
        dim=32, depth=2, heads=2, widths=(8, 16, 32), image_size=H, valid_ratio=10.0, valid_min_contrast=0.0
    )
    with torch.no_grad():
        net.pose_head[-1].weight.normal_(0, 0.05)
    return net.eval()


@pytest.fixture(scope="module")
def cli(world, tiny_model, tmp_path_factory):
    log = tmp_path_factory.mktemp("logs") / "metrics.csv"
    log.write_text(
        "epoch,step,train/reward_trans,train/reward_rot,train/loss\n0,0,-1.0,,0.5\n0,1,,-0.4,\n0,2,-0.5,-0.3,0.4\n"
    )

    def run(out, *extra, seed=0, n=2, figures=False, evaluator=_evaluator):
        argv = ["--checkpoints", f"tiny={tiny_model}", "copy-x0", "oracle", "--num-sequences", str(n)]
        argv += ["--rollouts", "2", "--steps", "3", "--batch-size", "2", "--seed", str(seed)]
        argv += ["--out", str(out), "--no-progress", "--num-exhibits", "1", "--train-logs", f"grpo={log}"]
        argv += [] if figures else ["--no-figures"]
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(
                evaluate_cli,
                "build_sources",
                lambda _, regimes, *a, **k: [s for s in world if s.regime in regimes],
            )
            mp.setattr(evaluate_cli, "_geometry_evaluator", lambda *a, **k: evaluator())
            return evaluate_cli.main(argv + list(extra))

    return run


@pytest.fixture(scope="module")
def full_run(cli, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    cli(out, figures=True)
    return out


TABLES = [f"{t}.{e}" for t in ("table1", "table2", "table_median", "table_gt") for e in ("md", "csv", "json")]


def _outputs(out):
    return {f: (out / f).read_text() for f in TABLES}, ResultStore(out / "results.jsonl").records()


def test_tiny_run_writes_every_file(full_run, world):
    out = full_run
    records = ResultStore(out / "results.jsonl").records()
    assert len(records) == 3 * 3 * 2 * 2  # methods x regimes x sequences x rollouts
    for name in ["run.json", "report.md", *TABLES]:
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    expected = ["bars.png", "distributions.png", "reward_curves.png"]
    for regime in ("seen", "counterfactual", "unseen"):
        expected += [f"trajectories_{regime}.png", f"film_{regime}_00000.png", f"clip_{regime}_00000.gif"]
    for name in expected:
        assert (out / "figures" / name).stat().st_size > 0, name
        assert f"figures/{name}" in report
    # the model's ODE rollout of every exhibit sequence is kept beside its SDE ones
    assert sorted(p.name for p in (out / "exhibits").glob("*__tiny_ODE.npz")) == [
        f"{regime}_00000__tiny_ODE.npz" for regime in ("counterfactual", "seen", "unseen")
    ]
    # the oracle method is the true render: PSNR at its cap, SSIM 1, and its T is the evaluator's own error
    oracle = [r for r in records if r["checkpoint"] == "oracle"]
    assert all(r["ssim"] == pytest.approx(1.0) and r["psnr"] == pytest.approx(100.0) for r in oracle)
    # T of copy-x0 and of the truth against the command (counterfactual: the mirrored command), by hand
    checked = [r for r in records if r["checkpoint"] != "tiny" and r["rollout"] == 0]
    seqs = [world[("seen", "counterfactual", "unseen").index(r["regime"])][r["index"]] for r in checked]
    videos = [
        s["frames"] if r["checkpoint"] == "oracle" else s["frames"][:1].expand_as(s["frames"])
        for r, s in zip(checked, seqs)
    ]
    t_est = _evaluator()(torch.stack(videos)).t[:, 1:].double()  # (n, T-1, 3)
    for r, s, te in zip(checked, seqs, t_est):
        sq = (te - s["t"][1:].double()).square().sum(-1)
        assert r["T"] == pytest.approx((sq.mean() + sq[-1]).item(), rel=1e-4, abs=1e-6)
        if r["checkpoint"] == "copy-x0":
            assert r["ssim"] < 1.0 and r["psnr"] < 100.0
    t1 = (out / "table1.md").read_text().splitlines()
    assert [line.split("|")[1].strip() for line in t1[2:5]] == ["tiny", "copy-x0", "oracle"]
    rows = {r[0]: r for r in csv.reader(open(out / "table2.csv"))}
    floor = [r["T"] for r in oracle if r["regime"] == "seen"]
    assert float(rows["oracle"][1]) == pytest.approx(sum(floor) / len(floor), rel=1e-6)
    js = json.loads((out / "table1.json").read_text())
    assert js["copy-x0"]["counterfactual"]["DTRI"]["n"] == 4


def test_resume_matches_uninterrupted_run(cli, full_run, tmp_path):
    tables, records = _outputs(full_run)

    part = tmp_path / "part"
    cli(part, n=1)  # a shorter run, then extended
    with pytest.raises(SystemExit, match="--resume"):
        cli(part)
    cli(part, "--resume")
    assert _outputs(part) == (tables, records)

    # a run killed mid-write: keep the first records and half of the next line, then resume
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "run.json").write_text((full_run / "run.json").read_text())
    lines = (full_run / "results.jsonl").read_text().splitlines(keepends=True)
    (killed / "results.jsonl").write_text("".join(lines[:7]) + lines[7][:20])
    cli(killed, "--resume")
    assert _outputs(killed) == (tables, records)

    with pytest.raises(SystemExit, match="seed"):
        cli(killed, "--resume", seed=1)


def test_seed_decides_the_rollouts(cli, full_run, tiny_model, tmp_path):
    # the same seed repeating itself is covered by the resume test (fresh runs equal to the full one)
    _, a = _outputs(full_run)
    cli(tmp_path / "c", "--checkpoints", f"tiny={tiny_model}", "oracle", "--regimes", "seen", seed=1)
    _, c = _outputs(tmp_path / "c")
    seen_tiny = lambda rs: [r["T"] for r in rs if r["checkpoint"] == "tiny" and r["regime"] == "seen"]  # noqa: E731
    assert len(seen_tiny(c)) == 4 and seen_tiny(a) != seen_tiny(c)
    oracle = lambda rs: [r for r in rs if r["checkpoint"] == "oracle" and r["regime"] == "seen"]  # noqa: E731
    assert oracle(a) == oracle(c)  # the pseudo-checkpoints draw no noise
    # the two rollouts of one context differ (SDE noise), so Table 2 has a within-sequence spread
    tiny = seen_tiny(a)
    assert all(not math.isclose(x, y) for x, y in zip(tiny[0::2], tiny[1::2]))


def test_bad_arguments_fail_early_and_leave_no_run(cli, tmp_path):
    with pytest.raises(SystemExit, match="no pretrained world model"):
        cli(tmp_path / "bad", "--checkpoints", f"x={tmp_path / 'missing.safetensors'}")
    assert not (tmp_path / "bad" / "run.json").exists()
    with pytest.raises(SystemExit):
        evaluate_cli.main(["--checkpoints", "truth=copy-x0", "--out", str(tmp_path / "t")])
    with pytest.raises(SystemExit):
        evaluate_cli.main(["--counterfactual", "sideways", "--out", str(tmp_path / "t")])
    with pytest.raises(SystemExit, match="unique"):
        evaluate_cli.main(["--checkpoints", "a=copy-x0", "a=oracle", "--out", str(tmp_path / "t")])


def test_resume_refuses_a_changed_evaluator(cli, tmp_path):
    out = tmp_path / "run"
    cli(out, "--checkpoints", "copy-x0", "--regimes", "seen", n=1)

    def retrained():
        net = _evaluator()
        with torch.no_grad():
            net.pose_head[-1].bias.add_(0.01)
        return net

    with pytest.raises(SystemExit, match="evaluator's code or weights changed"):
        cli(out, "--checkpoints", "copy-x0", "--regimes", "seen", "--resume", n=1, evaluator=retrained)
    cli(out, "--checkpoints", "copy-x0", "--regimes", "seen", "--resume", n=1)  # the same one resumes


def test_evaluator_inference_reaches_the_evaluator_and_is_a_frozen_setting(cli, tmp_path):
    """--evaluator-inference configures the 3D evaluator, is stored in run.json, and a resume with other
    options is refused (they move the readings); bad options are named."""
    built = []

    def recording():
        built.append(_evaluator())
        return built[-1]

    out = tmp_path / "run"
    opts = ["--checkpoints", "copy-x0", "--regimes", "seen"]
    cli(out, *opts, "--evaluator-inference", '{"parallel_pairs": true}', n=1, evaluator=recording)
    assert built[-1].inference.parallel_pairs
    assert json.loads((out / "run.json").read_text())["evaluator_inference"] == {"parallel_pairs": True}
    with pytest.raises(SystemExit, match="evaluator_inference"):
        cli(out, *opts, "--resume", n=1)
    with pytest.raises(SystemExit, match="has no option.*'cuda_grph'"):
        cli(tmp_path / "a", *opts, "--evaluator-inference", '{"cuda_grph": true}', n=1)
    with pytest.raises(SystemExit):
        cli(tmp_path / "b", *opts, "--evaluator-inference", "cuda_graph", n=1)  # not JSON
    assert not (tmp_path / "a").exists()


def test_fingerprint_covers_the_refinement_code(monkeypatch):
    """The evaluator's fingerprint changes when the refinement it calls changes (rlwg/evaluators/refine.py),
    not only its own module."""
    from pathlib import Path

    net = _evaluator()
    before = evaluate_cli.fingerprint(net)
    read = Path.read_bytes
    monkeypatch.setattr(
        Path, "read_bytes", lambda self: read(self) + (b"#" if self.name == "refine.py" else b"")
    )
    assert evaluate_cli.fingerprint(net) != before


def test_a_folder_of_another_size_is_resized_and_the_report_names_it(tiny_model, tmp_path, capsys):
    """Frames of 40 x 48 in a sequence folder reach the model at --size (K rescaled); the report says
    the truth is the folder's recorded frames, not the synthetic world's render."""
    from rlwg.data.sequences import write_sequence
    from rlwg.data.synthetic import SyntheticSequenceDataset

    data = tmp_path / "mydata"
    for i, seq in enumerate(SyntheticSequenceDataset("seen", "eval", 2, height=40, width=48)):
        write_sequence(data / f"seq{i}", seq["frames"], seq["R"], seq["t"], seq["K"])
    out = tmp_path / "out"
    seen_sizes = []

    def recording_evaluator():
        net = _evaluator()
        forward = net.forward

        def spy(video, *a, **k):
            seen_sizes.append(tuple(video.shape[-2:]))
            return forward(video, *a, **k)

        net.forward = spy
        return net

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate_cli, "_geometry_evaluator", lambda *a, **k: recording_evaluator())
        evaluate_cli.main([
            "--data", str(data), "--regimes", "seen", "counterfactual", "--size", str(H), str(W),
            "--checkpoints", f"tiny={tiny_model}", "copy-x0", "--num-sequences", "2", "--rollouts", "1",
            "--steps", "2", "--out", str(out), "--no-progress", "--no-figures",
        ])  # fmt: skip
    assert seen_sizes and set(seen_sizes) == {(H, W)}
    assert "frames of 40 x 48 resized to 32 x 32" in capsys.readouterr().err
    report = (out / "report.md").read_text()
    assert "synthetic world" not in report
    assert f"Ground truth of {data}: PSNR and SSIM against the recorded frames" in report
    assert f"sequence folder {data}, 32 x 32 frames" in report


@pytest.mark.parametrize("option", ["--cfg-scale", "--eta", "--shift", "--dtri-gamma"])
def test_a_nan_option_or_a_file_out_fails_before_any_output(tmp_path, option):
    out = tmp_path / "run"
    with pytest.raises(SystemExit, match=f"argument {option}: must be a finite number( > 0)?, got nan"):
        evaluate_cli.main(["--checkpoints", "copy-x0", option, "nan", "--out", str(out)])
    assert not out.exists()
    out.write_text("notes")
    with pytest.raises(SystemExit, match=f"argument --out: {out} is a file"):
        evaluate_cli.main(["--checkpoints", "copy-x0", "--out", str(out)])
    assert out.read_text() == "notes"


def test_the_report_says_how_many_sequences_were_evaluated(cli, tmp_path):
    out = tmp_path / "few"
    cli(out, "--checkpoints", "copy-x0", "--regimes", "seen", n=50)  # the world holds 2 per regime
    report = (out / "report.md").read_text()
    assert "2 sequences x 2 rollouts (asked 50 per regime; seen had fewer" in report
    assert "50 sequences" not in report


def test_sde_window_reaches_the_sampler_and_is_a_frozen_setting(cli, full_run, tmp_path):
    """``--sde-steps k``: only the first k of the sampler's steps draw noise. k = --steps is the default
    run exactly; k = 1 changes the model's rollouts and nothing else; a run cannot resume across k."""
    _, records = _outputs(full_run)
    key = lambda r: (r["checkpoint"], r["regime"], r["index"], r["rollout"])  # noqa: E731
    cli(tmp_path / "every", "--sde-steps", "3")
    assert _outputs(tmp_path / "every")[1] == records
    cli(tmp_path / "first", "--sde-steps", "1")
    first = {key(r): r for r in _outputs(tmp_path / "first")[1]}
    for r in records:
        moved = first[key(r)]["psnr"] != r["psnr"]
        assert moved == (r["checkpoint"] == "tiny"), key(r)
    with pytest.raises(SystemExit, match="sde_steps"):
        cli(tmp_path / "first", "--resume")
    with pytest.raises(SystemExit, match="--sde-steps: at most --steps"):
        cli(tmp_path / "bad", "--sde-steps", "4")
