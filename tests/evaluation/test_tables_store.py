"""Tables from hand-computed per-sequence results, and the JSON-lines store's resume behaviour."""

import csv
import json
import math

import pytest

from rlwg.evaluation.store import ResultStore, record_key
from rlwg.evaluation.tables import summarize, write_tables


def _rec(method, regime, index, rollout, **metrics):
    return dict(checkpoint=method, regime=regime, index=index, rollout=rollout, **metrics)


RECORDS = [
    # method A, seen: T = [[1, 3], [2, 6]] -> mean 3, pooled std sqrt(3.5), within-sequence std (1 + 2) / 2
    _rec("A", "seen", 0, 0, T=1.0, R=0.1, V=0.5, DTRI=0.50, psnr=20.0, ssim=0.5),
    _rec("A", "seen", 0, 1, T=3.0, R=0.3, V=0.7, DTRI=0.25, psnr=22.0, ssim=0.7),
    _rec("A", "seen", 1, 0, T=2.0, R=None, V=0.6, DTRI=0.75, psnr=24.0, ssim=0.6),
    _rec("A", "seen", 1, 1, T=6.0, R=0.2, V=0.6, DTRI=0.50, psnr=26.0, ssim=0.8),
    _rec("B", "seen", 0, 0, T=0.5, R=0.05, V=0.9, DTRI=0.9),
    _rec("B", "counterfactual", 0, 0, T=4.0, R=0.4, V=0.8, DTRI=0.8),
]


def test_summary_statistics_by_hand():
    s = summarize(RECORDS)
    t = s[("A", "seen", "T")]
    assert t.mean == pytest.approx(3.0) and t.std == pytest.approx(math.sqrt(3.5))
    assert t.std_within == pytest.approx(1.5) and (t.n, t.n_invalid) == (4, 0)
    assert t.median == pytest.approx(2.5)  # of 1, 2, 3, 6
    r = s[("A", "seen", "R")]  # the invalid rollout is left out of every statistic, and counted
    assert r.mean == pytest.approx(0.2) and r.std == pytest.approx(math.sqrt(0.02 / 3))
    assert r.std_within == pytest.approx(0.1) and (r.n, r.n_invalid) == (3, 1)
    assert r.median == pytest.approx(0.2)
    assert s[("A", "seen", "DTRI")].mean == pytest.approx(0.5)
    assert s[("B", "seen", "T")].std_within is None  # one rollout: no within-sequence spread
    assert ("B", "seen", "psnr") not in s


def test_tables_layout_and_values(tmp_path):
    paths = write_tables(RECORDS, tmp_path, methods=["B", "A"])
    assert {p.name for p in paths.values()} == {
        f"{t}.{e}" for t in ("table1", "table2", "table_median", "table_gt") for e in ("md", "csv", "json")
    }
    t1 = (tmp_path / "table1.md").read_text().splitlines()
    assert t1[0].startswith(
        "| Method | Seen T ↓ | Seen R ↓ | Seen V ↑ | Seen DTRI (%) ↑ | Counterfactual T ↓"
    )
    assert t1[2].startswith("| B | 0.500 |") and t1[3] == (
        "| A | 3.000 | 0.200 | 0.600 | 50.0 | – | – | – | – |"
    )
    t2 = (tmp_path / "table2.md").read_text()
    assert f"| A | 3.000 ± {math.sqrt(3.5):.3f} | 0.200 ± {math.sqrt(0.02 / 3):.3f} | – | – |" in t2
    assert "| A | 1.500 | 0.100 | – | – |" in t2  # the within-sequence std table
    rows = list(csv.reader(open(tmp_path / "table1.csv")))
    assert rows[0][:3] == ["method", "seen/T", "seen/R"] and rows[2][0] == "A"
    assert float(rows[2][4]) == pytest.approx(50.0)
    js = json.loads((tmp_path / "table2.json").read_text())
    assert js["A"]["seen"]["T"]["std"] == pytest.approx(math.sqrt(3.5))
    assert js["A"]["counterfactual"]["T"] is None
    assert "| A | 2.500 | 0.200 | – | – |" in (tmp_path / "table_median.md").read_text()
    med = list(csv.reader(open(tmp_path / "table_median.csv")))
    assert med[0][:3] == ["method", "seen/T_median", "seen/R_median"] and float(med[2][1]) == 2.5
    assert json.loads((tmp_path / "table_median.json").read_text())["A"]["seen"]["T"]["median"] == 2.5
    gt = (tmp_path / "table_gt.md").read_text()
    assert "| A | 23.00 | 0.6500 |" in gt and "| B | – | – |" in gt


def test_store_resume_truncated_line_and_order(tmp_path):
    path = tmp_path / "results.jsonl"
    store = ResultStore(path)
    store.add(RECORDS[3:])
    store.add(RECORDS[:3])
    assert len(store) == len(RECORDS)
    # an interrupted write leaves half a line: it is dropped on load and appends stay readable
    with open(path, "a") as f:
        f.write('{"checkpoint": "A", "regime": "un')
    again = ResultStore(path)
    assert [record_key(r) for r in again.records()] == sorted(record_key(r) for r in RECORDS)
    assert again.records() == ResultStore(path).records()
    again.add([_rec("C", "unseen", 0, 0, T=float("nan"), R=1.0)])
    third = ResultStore(path)
    assert ("C", "unseen", 0, 0) in third and third.records()[-1]["T"] is None
    # floats round-trip exactly
    x = 0.1 + 0.2
    third.add([_rec("D", "seen", 0, 0, T=x)])
    assert ResultStore(path).records()[-1]["T"] == x
    with pytest.raises(KeyError, match="rollout"):
        record_key({"checkpoint": "A", "regime": "seen", "index": 0})


def test_gt_table_says_psnr_is_not_available_without_a_true_video(tmp_path):
    from rlwg.evaluation.tables import write_tables

    nan = float("nan")
    records = [
        {"checkpoint": "sft", "regime": g, "index": i, "rollout": 0, "T": 0.1, "R": 0.2, "V": 0.5,
         "DTRI": 0.4, "psnr": 20.0 + i if g == "seen" else nan, "ssim": 0.5 if g == "seen" else nan}
        for g in ("seen", "counterfactual") for i in range(2)
    ]  # fmt: skip
    text = write_tables(records, tmp_path)["table_gt.md"].read_text()
    assert "| sft | 20.50 | 0.5000 | – | – |" in text
    assert "PSNR and SSIM are not available for counterfactual" in text
    write_tables(records[:2], tmp_path / "seen_only")
    assert "not available" not in (tmp_path / "seen_only" / "table_gt.md").read_text()
