"""scripts/phase_map.py: a wave wider than the passage backs up; the same lag at the nominal's width advances."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "phase_map.py"), *args], capture_output=True,
                          text=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT / "src")}, timeout=600)


def test_a_longer_wave_fits_kappa_1_4_only_at_the_nominal_width(tmp_path):
    out = tmp_path / "map.json"
    r = _run("--out", str(out), "--clearances", "1.4", "--dphi", "0,0.1", "--keep-envelope", "--time-limit", "3",
             "--workers", "1")
    assert r.returncode == 0, r.stderr
    cells = {(c["dphi_rad"], c["envelope_kept"]): c for c in json.loads(out.read_text())["cells"]}
    nominal, wider, kept = cells[(0.0, False)], cells[(0.1, False)], cells[(0.1, True)]
    # the tuned nominal's envelope just fits the κ 1.4 passage (8.4 cm) and it advances
    assert nominal["envelope_width_m"] < nominal["width_m"] and nominal["head_s_2s"] > 0.03
    # 0.1 rad longer at the same amplitude the wave is wider than the passage: the snake backs up
    assert wider["envelope_width_m"] > wider["width_m"] and wider["head_s_2s"] < 0.0
    # the same lag at the nominal's width (a smaller amplitude) fits and advances as fast as the nominal
    assert kept["damp_rad"] < 0 and kept["envelope_width_m"] == pytest.approx(nominal["envelope_width_m"], rel=0.015)
    assert kept["head_s_2s"] > 0.8 * nominal["head_s_2s"]
    assert kept["head_s_8s"] is None  # past the 3 s traversal


@pytest.mark.parametrize("args, msg", [(["--clearances", "0.9"], "above 1"), (["--dphi", "a,b"], "numbers"),
                                       (["--out", "/no/such/dir/m.json"], "folder does not exist"),
                                       (["--damp=-0.3"], "amplitude")])
def test_bad_arguments_are_one_line(args, msg):
    r = _run(*args)
    assert r.returncode != 0 and msg in r.stderr and r.stderr.strip().count("\n") == 0
