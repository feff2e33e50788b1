"""scripts/paired_rows.py: one controller's rows and its paired differences, on designed numbers."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from snakeop.analysis.store import ResultsStore, TrialRecord

ROOT = Path(__file__).resolve().parents[1]


def _store(path):
    # 8 scenarios at two clearances; "new" succeeds in 6 of 8, "old" in 4 (both in 4: pairs 0-3),
    # and where both succeed "new" is 1 cm/s faster in every pair
    recs = []
    for i in range(8):
        k = 1.4 if i % 2 else 1.6
        for c, ok, v in (("new", i < 6, 0.05), ("old", i < 4, 0.04)):
            recs.append(TrialRecord(campaign="paper_tuned", controller=c, scenario_id=f"s{i}", seed=i,
                                    scenario={"fixture": "straight", "clearance": k},
                                    metrics={"success": float(ok), "speed_m_s": v}, code_version="t"))
    with ResultsStore(path) as st:
        st.insert_many(recs)


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "paired_rows.py"), *args], capture_output=True,
                          text=True, env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""})


def test_rows_and_paired_differences(tmp_path):
    _store(tmp_path / "s.sqlite")
    out = tmp_path / "o.json"
    r = _run("--store", str(tmp_path / "s.sqlite"), "--controller", "new", "--against", "old", "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["n_rows"] == 8 and len(d["rows"]) == 8
    assert d["success_by_clearance"] == {"1.4": "3/4", "1.6": "3/4"}
    s = d["paired_success_vs"]["old"]
    assert s["point"] == pytest.approx(2 / 8) and s["n_pairs"] == 8 and s["lo"] <= 0.25 <= s["hi"]
    v = d["paired_speed_m_s_both_succeeded_vs"]["old"]
    assert v["n_pairs"] == 4 and v["point"] == pytest.approx(0.01) and v["lo"] == pytest.approx(0.01)


def test_bad_input_is_one_line(tmp_path):
    _store(tmp_path / "s.sqlite")
    r = _run("--store", str(tmp_path / "s.sqlite"), "--controller", "nobody", "--against", "old",
             "--out", str(tmp_path / "o.json"))
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and "nobody" in r.stderr
    r = _run("--store", str(tmp_path / "s.sqlite"), "--controller", "new", "--against", "old",
             "--out", str(tmp_path / "missing" / "o.json"))
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_pairs_with_rows_from_an_earlier_file(tmp_path):
    """--against-rows: the other controller's rows come from a file this script wrote (here
    "old" from one store, paired with "new" from another store that lacks it)."""
    _store(tmp_path / "s.sqlite")
    first = tmp_path / "old.json"
    assert _run("--store", str(tmp_path / "s.sqlite"), "--controller", "old", "--against", "new",
                "--out", str(first)).returncode == 0
    only_new = tmp_path / "new.sqlite"
    with ResultsStore(tmp_path / "s.sqlite", readonly=True) as src, ResultsStore(only_new) as dst:
        dst.insert_many([TrialRecord(campaign=r["campaign"], controller=r["controller"], scenario_id=r["scenario_id"],
                                     seed=r["seed"], scenario={"fixture": r["fixture"], "clearance": r["clearance"]},
                                     metrics={"success": r["success"], "speed_m_s": r["speed_m_s"]}, code_version="t")
                         for r in src.rows(campaign="paper_tuned") if r["controller"] == "new"])
    out = tmp_path / "o.json"
    r = _run("--store", str(only_new), "--controller", "new", "--against", "", "--against-rows", str(first),
             "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["paired_success_vs"]["old"]["point"] == pytest.approx(2 / 8)
    assert d["paired_speed_m_s_both_succeeded_vs"]["old"]["point"] == pytest.approx(0.01)
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    r = _run("--store", str(only_new), "--controller", "new", "--against", "", "--against-rows", str(bad),
             "--out", str(out))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "not a file of this script" in r.stderr
    other = json.loads(first.read_text()) | {"campaign": "quick"}
    bad.write_text(json.dumps(other))
    r = _run("--store", str(only_new), "--controller", "new", "--against", "", "--against-rows", str(bad),
             "--out", str(out))
    assert r.returncode == 2 and "campaign 'quick'" in r.stderr


def test_supervisor_share_by_outcome(tmp_path):
    # "new" passes s0-s5 with share 0.1 and jams s6-s7 at 0.8; "old" passes s0-s3 at 0.2 and
    # jams s4-s7 at 0.4: over all pairs new engages more, within both strata less / more
    recs = []
    for i in range(8):
        for c, ok, share in (("new", i < 6, 0.1 if i < 6 else 0.8), ("old", i < 4, 0.2 if i < 4 else 0.4)):
            recs.append(TrialRecord(campaign="paper_tuned", controller=c, scenario_id=f"s{i}", seed=i,
                                    scenario={"fixture": "straight", "clearance": 1.4},
                                    metrics={"success": float(ok), "speed_m_s": 0.04, "supervisor_fraction": share},
                                    code_version="t"))
    with ResultsStore(tmp_path / "s.sqlite") as st:
        st.insert_many(recs)
    out = tmp_path / "o.json"
    r = _run("--store", str(tmp_path / "s.sqlite"), "--controller", "new", "--against", "old", "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())["supervisor_share_by_outcome_vs"]["old"]
    assert d["all"]["diff"] == pytest.approx((6 * 0.1 + 2 * 0.8) / 8 - (4 * 0.2 + 4 * 0.4) / 8)
    assert d["both_succeeded"]["n"] == 4 and d["both_succeeded"]["diff"] == pytest.approx(-0.1)
    assert d["both_failed"]["n"] == 2 and d["both_failed"]["diff"] == pytest.approx(0.4)
    assert d["only_a_succeeded"]["n"] == 2 and d["only_a_succeeded"]["diff"] == pytest.approx(-0.3)
    assert "only_b_succeeded" not in d and "group=True" not in d  # no such pairs; no judged cell
