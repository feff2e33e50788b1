import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from snakeop.cli import main
from snakeop.dynamics.scene import FIXTURES


@pytest.mark.parametrize("fixture", FIXTURES)
def test_scene_writes_loadable_mjcf_and_png(tmp_path, fixture):
    xml, png = tmp_path / "s.xml", tmp_path / "s.png"
    assert main(["scene", "--fixture", fixture, "--clearance", "1.1", "--friction", "0.32",
                 "--out", str(xml), "--png", str(png)]) == 0
    model = mujoco.MjModel.from_xml_path(str(xml))
    assert model.nu == 15
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scene_gif(tmp_path):
    gif = tmp_path / "n.gif"
    assert main(["scene", "--fixture", "straight", "--out", str(tmp_path / "s.xml"), "--gif", str(gif),
                 "--duration", "1.0"]) == 0
    assert gif.read_bytes()[:6] == b"GIF89a"


def test_bad_parameters_are_clear_errors(capsys):
    assert main(["scene", "--clearance", "0.9"]) == 2
    err = capsys.readouterr().err
    assert "clearance" in err and "range" in err
    assert main(["scene", "--fixture", "spiral"]) == 2
    assert "fixture" in capsys.readouterr().err


def test_run_writes_the_documented_files(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--controller", "fixed", "--fixture", "straight", "--clearance", "4.0", "--out", str(out),
                 "--time-limit", "2", "--no-gif"]) == 0
    for f in ("log.npz", "meta.json", "events.json", "scene.xml"):
        assert (out / f).exists(), f
    meta = json.loads((out / "meta.json").read_text())
    assert meta["mjcf_hash"] and meta["code_version"] and meta["spec"]["n_links"] == 16


def test_bench_sim_prints_one_json_object():
    r = subprocess.run([sys.executable, "-m", "snakeop.cli", "bench", "sim", "--json", "--duration", "0.6"],
                       capture_output=True, text=True, check=True, timeout=300)
    d = json.loads(r.stdout)
    assert set(d["fixtures"]) == set(FIXTURES)
    for v in d["fixtures"].values():
        assert v["real_time_factor"] > 0 and v["loop_over_bare"] > 0


# ---------------------------------------------------------------------------------- the edges a user hits first
import math  # noqa: E402
import os  # noqa: E402
import sqlite3  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def _err_line(capsys, cmd: str) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"snakeop {cmd}: error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err  # one line, no traceback
    assert err.rstrip().endswith(lines[0])  # and it is the last word
    return lines[0]


@pytest.mark.parametrize("value", ["-5", "0", "nan"])
def test_run_refuses_a_bad_time_limit_before_writing(tmp_path, capsys, value):
    out = tmp_path / "run"
    assert main(["run", "--time-limit", value, "--out", str(out), "--no-gif"]) == 2
    line = _err_line(capsys, "run")
    assert "--time-limit" in line and value in line
    assert not out.exists()


def test_scene_refuses_a_bad_duration_before_writing(tmp_path, capsys):
    xml = tmp_path / "s.xml"
    assert main(["scene", "--duration", "-1", "--out", str(xml)]) == 2
    assert "--duration" in _err_line(capsys, "scene") and not xml.exists()


def test_run_checks_its_output_folder_before_simulating(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("keep me")
    for out, what in ((f, "is a file"), (f / "below", f"lies below the file {f}"),
                      (Path("/proc/snakeop_no/run"), "is not writable")):
        t0 = time.perf_counter()
        assert main(["run", "--out", str(out), "--time-limit", "30", "--no-gif"]) == 2
        line = _err_line(capsys, "run")
        assert f"--out {out} {what}" in line
        assert time.perf_counter() - t0 < 5.0  # refused before a 30 s traversal
    assert f.read_text() == "keep me"


def test_a_checkpoint_for_another_spec_is_a_clean_error(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text("n_links = 12\n")
    assert main(["run", "--controller", "gano", "--spec", str(spec), "--out", str(tmp_path / "r"), "--no-gif",
                 "--time-limit", "1"]) == 2
    line = _err_line(capsys, "run")
    assert "spec" in line and "checkpoint" in line
    assert not (tmp_path / "r" / "log.npz").exists()


def test_run_gait_file_sets_the_nominal_gait(tmp_path, capsys):
    # zero amplitude: the commanded joints stay straight (|q| tiny), unlike the default gait
    gait = tmp_path / "g.toml"
    gait.write_text("amplitude_rad = 0.0\nfrequency_hz = 0.5\nphase_lag_rad = -0.6\n")
    logs = {}
    for name, extra in (("flat", ["--gait", str(gait)]), ("default", [])):
        out = tmp_path / name
        assert main(["run", "--fixture", "straight", "--clearance", "4.0", "--time-limit", "3", "--no-gif",
                     "--out", str(out), *extra]) == 0
        with np.load(out / "log.npz") as z:
            logs[name] = z["q_cmd"][-40:]
    capsys.readouterr()
    assert np.max(np.abs(logs["flat"])) < 0.05 < np.max(np.abs(logs["default"]))
    gait.write_text("amplitude_rad = 0.5\nphase_lag_rad = -0.6\n")
    assert main(["run", "--gait", str(gait), "--out", str(tmp_path / "x")]) == 2
    assert "exactly one of omega_rad_s or frequency_hz" in _err_line(capsys, "run")


def _real_store(tmp_path) -> Path:
    from snakeop.analysis.store import ResultsStore, TrialRecord

    p = tmp_path / "real.sqlite"
    with ResultsStore(p) as st:
        for i in range(40):
            st.insert(TrialRecord("c", "fixed", f"s{i}", i, metrics={"success": 1.0, "speed_m_s": 0.01 * i},
                                  config={"pad": "x" * 2000}))
    return p


def test_report_and_evaluate_refuse_bad_stores_without_touching_them(tmp_path, capsys):
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    text = tmp_path / "notes.sqlite"
    text.write_text("not a database " * 100)
    real = _real_store(tmp_path)
    trunc = tmp_path / "trunc.sqlite"
    with sqlite3.connect(real) as c:  # checkpoint the WAL into the main file before cutting it
        c.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    data = real.read_bytes()
    trunc.write_bytes(data[: len(data) // 3])
    for bad in (empty, text, trunc):
        before = bad.read_bytes()
        assert main(["report", "--store", str(bad), "--out", str(tmp_path / "rep")]) == 2
        line = _err_line(capsys, "report")
        assert str(bad) in line
        assert bad.read_bytes() == before and not Path(f"{bad}-wal").exists()  # readers never write their input
    assert empty.stat().st_size == 0
    # a ceiling table that is not there, or not a ceiling table: one line, nothing written
    notes = tmp_path / "notes.csv"
    notes.write_text("a,b\n1,2\n")
    for bad, said in ((tmp_path / "none.csv", "no such file"), (notes, "not the ceiling table's")):
        assert main(["report", "--store", str(real), "--out", str(tmp_path / "rep2"), "--ceiling", str(bad)]) == 2
        assert said in _err_line(capsys, "report")
        assert not (tmp_path / "rep2").exists()
    for bad in (text, trunc):
        assert main(["evaluate", "--store", str(bad), "--out", str(tmp_path / "ev"), "--controllers", "fixed",
                     "--scenarios", "1", "--workers", "1", "--no-progress"]) == 2
        assert str(bad) in _err_line(capsys, "evaluate")


def test_controller_kwargs_help_example_is_accepted():
    from snakeop.cli.evaluate import CONTROLLER_KWARGS_EXAMPLE
    from snakeop.experiments.campaign import check_controllers, preset

    kw = json.loads(CONTROLLER_KWARGS_EXAMPLE)
    check_controllers(preset("quick", controllers=tuple(kw), controller_kwargs=kw))
    r = subprocess.run([sys.executable, "-m", "snakeop.cli", "evaluate", "--help"], capture_output=True, text=True,
                       timeout=120, check=True)
    assert "".join(CONTROLLER_KWARGS_EXAMPLE.split()) in "".join(r.stdout.split())


def test_evaluate_checks_checkpoints_before_the_campaign(tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(["evaluate", "--controllers", "fixed,gano", "--scenarios", "1", "--workers", "1", "--out", str(out),
                 "--controller-kwargs", json.dumps({"gano": {"checkpoint": str(tmp_path / "missing")}}),
                 "--no-progress"]) == 2
    line = _err_line(capsys, "evaluate")
    assert "controller 'gano'" in line and str(tmp_path / "missing") in line
    assert not (out / "results.sqlite").exists()


def test_evaluate_leaves_trials_claimed_by_a_live_process_and_exits_nonzero(tmp_path, capsys):
    import socket

    from snakeop.analysis.store import ResultsStore
    from snakeop.experiments.campaign import build_trials, sample_design

    out = tmp_path / "ev"
    args = ["evaluate", "--controllers", "fixed", "--scenarios", "2", "--time-limit", "1", "--workers", "1",
            "--out", str(out), "--no-progress", "--no-traces", "--name", "shared"]
    from snakeop.cli.evaluate import add_arguments, config_from
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = config_from(p.parse_args(args[1:]))
    keys = [t["task_id"] for t in build_trials(cfg, sample_design(cfg.space, cfg.n_scenarios, cfg.seed))]
    other = f"{socket.gethostname()}:{os.getppid()}"  # a live process that is not us
    with ResultsStore(cfg.store_path) as st:
        got, _ = st.claim(keys[:1], owner=other)
        assert got == keys[:1]
    assert main(args) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_new"] == 1 and summary["n_claimed_elsewhere"] == 1 and not summary["complete"]
    with ResultsStore(cfg.store_path) as st:
        assert st.pending(keys) == keys[:1] and st.claims() == {keys[0]: other}
        st.release(other)
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["n_new"] == 1


@pytest.mark.slow
def test_ray_at_an_unreachable_address_fails_fast(tmp_path, capsys):
    pytest.importorskip("ray")
    t0 = time.perf_counter()
    assert main(["evaluate", "--controllers", "fixed", "--scenarios", "1", "--out", str(tmp_path / "ev"),
                 "--backend", "ray", "--address", "127.0.0.1:1", "--no-progress"]) == 2
    assert time.perf_counter() - t0 < 20.0
    line = _err_line(capsys, "evaluate")
    assert "no Ray cluster answers at 127.0.0.1:1" in line


def test_help_is_fast_and_lazy():
    code = ("import sys, time; t=time.perf_counter(); from snakeop.cli import main; "
            "rc = main(['--help']); print(sorted(m for m in ('mujoco', 'torch', 'casadi') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip().splitlines()[-1] == "[]"


def _ray_campaign_under_way(tmp_path, psutil):
    """A Ray-backed `snakeop evaluate` subprocess, returned once a Ray task of it is running."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.Popen([sys.executable, "-m", "snakeop.cli", "evaluate", "--controllers", "fixed",
                             "--scenarios", "4", "--time-limit", "20", "--backend", "ray", "--workers", "1",
                             "--out", str(tmp_path / "ev"), "--no-progress", "--no-traces"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    me = psutil.Process(proc.pid)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        # a worker running our task: ray.init has returned and the campaign is under way
        if any("ray::_ray_task" in " ".join(k.cmdline()) for k in me.children(recursive=True)):
            return proc, me.children(recursive=True)
        time.sleep(0.5)
    proc.kill()
    raise AssertionError("no Ray task ever ran")


def _all_gone(psutil, family) -> bool:
    _, still = psutil.wait_procs(family, timeout=40)
    return not [p for p in still if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


@pytest.mark.slow
def test_sigterm_of_a_ray_run_leaves_no_ray_processes(tmp_path):
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("ray")
    import signal

    proc, family = _ray_campaign_under_way(tmp_path, psutil)
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, proc.stderr.read()[-2000:]
    assert _all_gone(psutil, family)


@pytest.mark.slow
def test_kill_9_of_a_ray_run_leaves_no_ray_processes(tmp_path):
    """No handler runs on SIGKILL: the watchdog the backend spawned reaps what ray.init started."""
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("ray")
    proc, family = _ray_campaign_under_way(tmp_path, psutil)
    proc.kill()
    proc.wait(timeout=30)
    assert _all_gone(psutil, family)


@pytest.mark.parametrize("value,word", [("1.3", "LO,HI"), ("1.5,1.3", "clearance_range"), ("1.3,x", "x")])
def test_targets_refuses_a_bad_clearance_range_before_writing(tmp_path, capsys, value, word):
    out = tmp_path / "d"
    assert main(["targets", "--preset", "scale", "--out", str(out), "--episodes", "1",
                 "--clearance-range", value]) == 2
    assert word in _err_line(capsys, "targets")
    assert not out.exists()
