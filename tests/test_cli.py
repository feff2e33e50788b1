import json
import subprocess
import sys

import mujoco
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
