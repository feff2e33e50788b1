"""Results store: schema, idempotent inserts, and kill -9 / resume without loss or duplicates."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from snakeop.analysis.store import MAIN_METRICS, ResultsStore, TrialRecord, make_trial_key

N_TRIALS = 40

# A campaign worker: writes trial i's row (metrics a pure function of i) for each pending key.
WORKER = textwrap.dedent(
    """
    import sys, time
    from snakeop.analysis.store import ResultsStore, TrialRecord, make_trial_key
    path, n, delay, mode = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    def rec(i):
        return TrialRecord(campaign="c1", controller="gano", scenario_id=f"sc{i % 7}", seed=i,
                           scenario={"fixture": "straight", "clearance": 1.1, "friction": 0.45},
                           metrics={"success": float(i % 2), "speed_m_s": 0.01 * i, "failure_mode": "",
                                    "extra": i * 1.5},
                           code_version="test", mjcf_hash="h", config={"i": i})
    keys = [make_trial_key("c1", "gano", f"sc{i % 7}", i) for i in range(n)]
    with ResultsStore(path) as st:
        todo = set(st.pending(keys))
        if mode == "batch_hang":
            with st.batch():
                for i in range(n):
                    st.insert(rec(i))
                print("inside", flush=True)
                time.sleep(120)
        for i in range(n):
            if keys[i] in todo:
                st.insert(rec(i))
                print(keys[i], flush=True)
                time.sleep(delay)
    """
)


def _run_worker(path: Path, *, delay: float, mode: str = "rows", kill_after: int | None = None) -> list[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", WORKER, str(path), str(N_TRIALS), str(delay), mode],
                            stdout=subprocess.PIPE, text=True, env=env)
    lines = []
    assert proc.stdout is not None
    if kill_after is None:
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0
        return out.split()
    for line in proc.stdout:
        lines.append(line.strip())
        if len(lines) >= kill_after:
            os.kill(proc.pid, signal.SIGKILL)
            break
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    return lines


def _check_complete(path: Path) -> None:
    conn = sqlite3.connect(str(path))
    keys = [r[0] for r in conn.execute("SELECT trial_key FROM traversals")]
    conn.close()
    expected = {make_trial_key("c1", "gano", f"sc{i % 7}", i) for i in range(N_TRIALS)}
    assert len(keys) == N_TRIALS and set(keys) == expected  # no loss, no duplicates
    with ResultsStore(path) as st:
        rows = {r["seed"]: r for r in st.rows(campaign="c1")}
    for i in range(N_TRIALS):
        assert rows[i]["speed_m_s"] == pytest.approx(0.01 * i)
        assert rows[i]["extra"] == pytest.approx(i * 1.5)
        assert rows[i]["config"] == {"i": i}


def test_sigkill_mid_campaign_then_resume(tmp_path):
    db = tmp_path / "r.sqlite"
    printed = _run_worker(db, delay=0.02, kill_after=13)
    with ResultsStore(db) as st:
        done = st.done_keys("c1")
        keys = [make_trial_key("c1", "gano", f"sc{i % 7}", i) for i in range(N_TRIALS)]
        pend = st.pending(keys)
    # every key reported committed is there; the store holds a prefix of the campaign
    assert set(printed) <= done
    assert 13 <= len(done) < N_TRIALS
    assert done == set(keys[: len(done)]) and pend == keys[len(done):]
    resumed = _run_worker(db, delay=0.0)
    assert resumed == keys[len(done):]
    _check_complete(db)


def test_sigkill_inside_batch_commits_nothing(tmp_path):
    db = tmp_path / "r.sqlite"
    assert _run_worker(db, delay=0.0, mode="batch_hang", kill_after=1) == ["inside"]
    with ResultsStore(db) as st:
        assert st.count() == 0
    _run_worker(db, delay=0.0)
    _check_complete(db)


def _rec(seed=0, controller="fixed", **metrics):
    return TrialRecord(campaign="c", controller=controller, scenario_id="s", seed=seed,
                       scenario={"fixture": "elbow", "clearance": 1.2, "width_m": 0.072, "sensor_condition": "nominal"},
                       metrics=metrics, code_version="v", mjcf_hash="abc", config={"a": [1, 2]})


def test_insert_is_idempotent_and_roundtrips(tmp_path):
    with ResultsStore(tmp_path / "s.sqlite") as st:
        assert st.insert(_rec(success=1.0, speed_m_s=0.04, cost=math.nan, failure_mode="", wave_coherence=0.9))
        assert not st.insert(_rec(success=0.0, speed_m_s=99.0))  # same key: ignored, first row kept
        assert st.insert_many([_rec(seed=1), _rec(seed=1), _rec(seed=2)]) == 2
        rows = st.rows(controller="fixed")
        assert st.count() == 3 and [r["seed"] for r in rows] == [0, 1, 2]
        r0 = rows[0]
        assert r0["speed_m_s"] == 0.04 and r0["success"] == 1.0 and math.isnan(r0["cost"])
        assert r0["wave_coherence"] == 0.9 and r0["fixture"] == "elbow" and r0["width_m"] == 0.072
        assert math.isnan(r0["friction"]) and r0["config"] == {"a": [1, 2]} and r0["mjcf_hash"] == "abc"
        assert r0["timestamp"].endswith("+00:00")
        assert set(MAIN_METRICS) <= set(r0)
        mode = st._conn.execute("PRAGMA journal_mode").fetchone()[0]
        assert mode == "wal"
        st.set_physical_limit("straight", 1.2, 0.06)
        st.set_physical_limit("straight", 1.2, 0.07)
        assert st.physical_limits() == [{"fixture": "straight", "clearance": 1.2, "best_speed": 0.07}]


def test_validation(tmp_path):
    with pytest.raises(ValueError, match="scenario key"):
        TrialRecord(campaign="c", controller="x", scenario_id="s", seed=0, scenario={"fixtur": "a"})
    with pytest.raises(ValueError, match="campaign"):
        make_trial_key("a|b", "x", "s", 0)
    with pytest.raises(ValueError, match="seed"):
        make_trial_key("a", "x", "s", -1)
    with pytest.raises(ValueError, match="metric"):
        TrialRecord(campaign="c", controller="x", scenario_id="s", seed=0, metrics={"m": [1, 2]})
    with ResultsStore(tmp_path / "v.sqlite") as st:
        with pytest.raises(ValueError, match="best_speed"):
            st.set_physical_limit("straight", 1.2, -1.0)
        assert st.pending(["a", "b", "a"]) == ["a", "b"]


def test_two_concurrent_writers_no_duplicates(tmp_path):
    db = tmp_path / "r.sqlite"
    ResultsStore(db).close()  # schema first, so both workers only insert
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, str(db), str(N_TRIALS), "0.0", "rows"],
                              stdout=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    for p in procs:
        p.communicate(timeout=120)
        assert p.returncode == 0
    _check_complete(db)


# ---------------------------------------------------------------------------------- claims and pinning
def test_claims_share_work_and_dead_or_stale_owners_are_taken_over(tmp_path):
    import os
    import socket
    import subprocess
    import sys

    from snakeop.analysis.store import ResultsStore

    host = socket.gethostname()
    keys = [f"c|fixed|s{i}|{i}" for i in range(4)]
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_owner = f"{host}:{int(dead.stdout)}"  # that process has exited
    live_owner = f"{host}:{os.getppid()}"
    with ResultsStore(tmp_path / "s.sqlite") as st:
        assert st.claim(keys[:2], owner=live_owner) == (keys[:2], {})
        assert st.claim(keys[2:3], owner=dead_owner) == (keys[2:3], {})
        mine, others = st.claim(keys, owner="me:1")
        assert mine == keys[2:] and others == {live_owner: 2}  # the dead owner's key is taken over
        # a live owner whose heartbeat is older than stale_s loses its claims too
        st._conn.execute("UPDATE claims SET heartbeat = heartbeat - 1000 WHERE owner = ?", (live_owner,))
        assert st.claim(keys, owner="me:1", stale_s=120.0) == (keys, {})
        st.release("me:1")
        assert st.claims() == {}


def test_a_campaign_name_is_pinned_to_its_design(tmp_path):
    from snakeop.analysis.store import ResultsStore, StoreError

    with ResultsStore(tmp_path / "s.sqlite") as st:
        st.pin_campaign("c", {"n_scenarios": 8, "seed": 0})
        st.pin_campaign("c", {"seed": 0, "n_scenarios": 8})  # same identity: fine
        with pytest.raises(StoreError, match="n_scenarios: stored 8, now 280"):
            st.pin_campaign("c", {"n_scenarios": 280, "seed": 0})


def test_readonly_store_never_writes(tmp_path):
    from snakeop.analysis.store import ResultsStore, StoreError, TrialRecord

    p = tmp_path / "s.sqlite"
    with ResultsStore(p) as st:
        st.insert(TrialRecord("c", "fixed", "s0", 0, metrics={"success": 1.0}))
    before = p.read_bytes()
    with ResultsStore(p, readonly=True) as st:
        assert st.count() == 1
        with pytest.raises(StoreError, match="read-only"):
            st.set_physical_limit("straight", 1.4, 0.01)
    assert p.read_bytes() == before
    with pytest.raises(StoreError, match="does not exist"):
        ResultsStore(tmp_path / "none.sqlite", readonly=True)
    assert not (tmp_path / "none.sqlite").exists()
