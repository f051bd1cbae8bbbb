"""benchmarks/grounding_paired.py: paired differences over sequences against hand-computed answers."""

import json
import math

import pytest


def test_t_quantiles_match_the_standard_table(load_benchmark):
    gp = load_benchmark("grounding_paired")
    # Student t 0.975 quantiles from a printed table (independent of the code's table and expansion)
    for df, want in [(1, 12.706), (4, 2.776), (12, 2.179), (20, 2.086), (40, 2.021), (120, 1.980)]:
        assert gp.t975(df) == pytest.approx(want, abs=1.5e-3), df


def _record(method, index, rollout, T, valid=True):
    return {
        "checkpoint": method,
        "regime": "counterfactual",
        "index": index,
        "rollout": rollout,
        "T": T if valid else None,
        "R": 0.1 if valid else None,
        "DTRI": 0.5 if valid else None,
        "V": 0.25 * (1 + rollout),  # image scores exist for unreadable rollouts too
        "psnr": 20.0 + T if T is not None else 20.0,
        "valid": valid,
    }


def test_paired_differences_by_hand(tmp_path, load_benchmark):
    gp = load_benchmark("grounding_paired")
    records = []
    for i, (ref, a, b) in enumerate([(2.0, 1.0, 1.0), (4.0, 3.0, 2.0), (6.0, 6.0, None)]):
        records += [_record("sft", i, 0, ref), _record("sft", i, 1, ref)]
        records += [_record("grpo", i, 0, a), _record("grpo", i, 1, b, valid=b is not None)]
    path = tmp_path / "results.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in records))
    out = tmp_path / "paired.json"
    assert gp.main([str(path), "--reference", "sft", "--out", str(out)]) == 0
    d = json.loads(out.read_text())["differences"]["sft"]["grpo"]["counterfactual"]
    # per sequence: grpo means 1.0, 2.5, 6.0 (its unreadable rollout left out) against 2, 4, 6
    diffs = [-1.0, -1.5, 0.0]
    mean = sum(diffs) / 3
    sd = math.sqrt(sum((x - mean) ** 2 for x in diffs) / 2)
    assert d["T"]["n"] == 3 and d["T"]["mean"] == pytest.approx(mean)
    assert d["T"]["half_width"] == pytest.approx(4.3027 * sd / math.sqrt(3), rel=1e-4)
    # unreadable share per sequence: 0, 0, 0.5 against 0
    assert d["unreadable"]["mean"] == pytest.approx(0.5 / 3)
    assert d["R"]["mean"] == pytest.approx(0.0) and d["DTRI"]["mean"] == pytest.approx(0.0)
    # V averages every rollout, the unreadable one included: the same 0.375 per sequence for both methods
    assert d["V"]["n"] == 3 and d["V"]["mean"] == pytest.approx(0.0)
    # PSNR of grpo's unreadable rollout (20) enters: sequence 2 gives (26 + 20) / 2 - 26 = -3
    assert d["psnr"]["mean"] == pytest.approx((-1.0 - 1.5 - 3.0) / 3)
    assert d["ssim"]["n"] == 0  # no record has it


def test_unknown_reference_is_a_clear_error(tmp_path, load_benchmark):
    gp = load_benchmark("grounding_paired")
    path = tmp_path / "results.jsonl"
    path.write_text(json.dumps(_record("sft", 0, 0, 1.0)))
    with pytest.raises(SystemExit):
        gp.main([str(path), "--reference", "nope"])
