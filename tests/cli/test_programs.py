"""The command-line programs (``python -m rlwg.<program>``, the top floor): each documented command names
one of them, and each runs its job."""

import json
import re
import runpy
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
# the programs: the modules directly in rlwg/ that run as __main__ (tests/test_layering.py keeps them there)
PROGRAMS = tuple(
    p.stem for p in sorted((ROOT / "rlwg").glob("*.py")) if 'if __name__ == "__main__":' in p.read_text()
)
DOCUMENTED = ("README.md", "Makefile", "pyproject.toml", "docs/*.md", "configs/*.yaml", "rlwg/**/*.py",
              "benchmarks/**/*.md", "benchmarks/**/*.py", "benchmarks/**/*.sh")  # fmt: skip


def documented_commands() -> dict[str, list[str]]:
    """``{module: [where it is written, ...]}`` for every ``python -m rlwg...`` of the documentation."""
    found: dict[str, list[str]] = {}
    for pattern in DOCUMENTED:
        for path in sorted(ROOT.glob(pattern)):
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                for module in re.findall(r"python3? -m (rlwg(?:\.\w+)+)", line):
                    found.setdefault(module, []).append(f"{path.relative_to(ROOT)}:{n}")
    return found


def test_every_documented_command_is_a_program():
    commands = documented_commands()
    assert {"rlwg.fit", "rlwg.evaluate", "rlwg.convert"} <= set(commands)  # the scan reads the files
    assert {"fit", "evaluate", "convert"} <= set(PROGRAMS)
    wrong = {m: where for m, where in commands.items() if m.removeprefix("rlwg.") not in PROGRAMS}
    assert not wrong, f"documented commands that are not programs of rlwg/ (PROGRAMS): {wrong}"


@pytest.mark.parametrize("program", PROGRAMS)
def test_each_program_runs_as_python_m_and_names_itself(program, monkeypatch, capsys):
    assert (ROOT / "rlwg" / f"{program}.py").is_file()
    monkeypatch.setattr(sys, "argv", [program, "--help"])
    with pytest.raises(SystemExit) as done:
        runpy.run_module(f"rlwg.{program}", run_name="__main__", alter_sys=False)
    assert done.value.code == 0
    assert f"usage: python -m rlwg.{program}" in capsys.readouterr().out


def test_sft_psnr_prints_and_writes_markdown(tmp_path, capsys):
    from rlwg.sft_psnr import main

    md = tmp_path / "sft.md"
    main(["--num", "1", "--num-steps", "1", "--cache-dir", str(tmp_path / "cache"), "--markdown", str(md)])
    out = capsys.readouterr().out
    assert "sft_default: 1 eval sequences per regime" in out and "mirror_control" in out
    lines = md.read_text().splitlines()
    assert lines[0] == "| steps | cfg | regime | PSNR rollout (dB) | PSNR copy-x_0 (dB) | gain (dB) |"
    assert [ln.split("|")[3].strip() for ln in lines[2:]] == [
        "seen", "counterfactual", "unseen", "mirror_control", "mirror_vs_original_mean_abs_diff"
    ]  # fmt: skip


def test_synthetic_clips_writes_the_strip_the_animation_and_the_plot(tmp_path, capsys):
    from rlwg.data.synthetic import sample_sequence
    from rlwg.synthetic_clips import main

    H, W, T = 12, 16, 3
    out = tmp_path / "clips" / "clip.gif"
    main(["--num", "2", "--height", str(H), "--width", str(W), "--num-frames", str(T), "--scale", "1",
          "--out", str(out)])  # fmt: skip
    assert "scene seeds" in capsys.readouterr().out
    strip = iio.imread(out.with_name("clip_strip.png"))
    # per sequence: a row of frames, a row of depths, a 4-pixel white gap; a 2-pixel gap after each frame
    assert strip.shape[:2] == (2 * (2 * H + 4), T * (W + 2))
    first = sample_sequence("seen", "eval", 0, height=H, width=W, num_frames=T)["frames"]  # (T, 3, H, W)
    expected = np.floor(first.permute(0, 2, 3, 1).clamp(0, 1).numpy() * np.float32(255) + np.float32(0.5))
    for k in range(T):
        np.testing.assert_array_equal(strip[:H, k * (W + 2) : k * (W + 2) + W, :3], expected[k])
    movie = iio.imread(out, index=None)
    assert movie.shape[:3] == (T, 2 * H, 2 * W + 2)
    assert iio.imread(out.with_name("clip_topdown.png")).ndim == 3
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "clip.mp4")])


def test_evaluator_report_scores_an_evaluator_export(tmp_path, capsys):
    from rlwg.evaluator_report import COLUMNS, main
    from rlwg.evaluators.tiny_geometry import WEIGHTS_DIR

    # the shipped network without its (slow on the CPU) refinement: then --compare-network's
    # network-only row is the same evaluator, and must read the same figures
    meta = json.loads((WEIGHTS_DIR / "tiny_geometry.json").read_text())
    meta["config"]["refine_iters"] = []
    (tmp_path / "net.json").write_text(json.dumps(meta))
    (tmp_path / "net.safetensors").symlink_to(WEIGHTS_DIR / "tiny_geometry.safetensors")
    js, md = tmp_path / "fig.json", tmp_path / "fig.md"
    result = main(["--weights", str(tmp_path / "net"), "--regimes", "seen", "--num", "1", "--device", "cpu",
                   "--blur", "1.0", "--noise", "0.05", "--compare-network", "--out", str(js),
                   "--markdown", str(md)])  # fmt: skip
    assert json.loads(js.read_text()) == result
    rows = result["regimes"]["seen"]
    assert list(rows) == ["clean", "blur_1", "noise_0.05"]
    assert result["network_only"]["seen"]["clean"] == rows["clean"]
    for row in rows.values():
        assert set(COLUMNS) <= set(row)
        assert row["rot_err_last_deg"] >= 0 and 0 <= row["depth_coverage"] <= 1 and 0 <= row["valid"] <= 1
    assert 0 <= result["pure_noise_valid_fraction"] <= 1
    assert result["meta"]["trained_steps"] == meta["trained_steps"]
    assert md.read_text().startswith(f"# TinyGeometryNet figures: `{tmp_path / 'net'}`")
    assert "network only" in capsys.readouterr().out
