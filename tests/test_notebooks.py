"""The analysis notebooks (jupytext percent scripts) execute end to end and write their outputs."""

from __future__ import annotations

import json
import os
import runpy
from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"


def _execute(path: Path, out: Path, monkeypatch) -> None:
    """Convert with jupytext and run with nbclient (kernel python3); runpy if those are missing."""
    monkeypatch.setenv("SNAKEOP_NB_OUT", str(out))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    try:
        import jupytext
        import nbclient
    except ImportError:  # pragma: no cover - the dev extra provides both
        runpy.run_path(str(path), run_name="__main__")
        return
    nb = jupytext.read(path)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(out)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors, errors


@pytest.mark.slow
def test_stability_notebook(tmp_path, monkeypatch):
    _execute(NB_DIR / "stability.py", tmp_path, monkeypatch)
    s = json.loads((tmp_path / "stability_summary.json").read_text())
    og = s["open_ground"]
    assert og["max_abs_nonneutral"] < 1.0
    assert all(abs(v - 1.0) < 1e-3 for v in og["neutral_multipliers_abs"])
    g = s["incremental_gain"]
    assert g["empirical_max_ratio"] <= g["analytic_bound"] * (1 + 1e-5)
    assert (tmp_path / "floquet_multipliers.png").stat().st_size > 0
    assert (tmp_path / "incremental_gain.png").stat().st_size > 0


@pytest.mark.slow
def test_saturation_notebook(tmp_path, monkeypatch):
    monkeypatch.setenv("SNAKEOP_NB_SECONDS", "3")
    _execute(NB_DIR / "saturation.py", tmp_path, monkeypatch)
    s = json.loads((tmp_path / "saturation_summary.json").read_text())
    assert set(s) == {"1.4", "1.8"}
    from snakeop.core.spec import SnakeSpec
    from snakeop.serpenoid import SaturationLimits

    sp = SnakeSpec()
    peak = sp.actuator.peak_torque_nm
    knee_rad = SaturationLimits.from_spec(sp).knee * SaturationLimits.from_spec(sp).limit_rad
    for rep in s.values():
        assert set(rep) == {"fixed_open_space", "fixed", "impedance"}
        for r in rep.values():
            assert r["n_ticks"] == 3 * 80  # 3 s at the 80 Hz control rate, no early stop
            # both nominal amplitudes (0.5 and 0.28 rad) and these corrections stay inside
            # sat's identity region: the smooth saturation never acts
            assert r["sat"]["any_frac"] == 0.0
        assert sp.gait.amplitude_rad < knee_rad
        # the open-space wave is pressed into the walls and drives joints into the (derated)
        # torque limit; the tuned short, small wave keeps a wide margin (measured ~2e-4 vs 2.26 N m)
        op, fx = rep["fixed_open_space"]["torque"], rep["fixed"]["torque"]
        assert 0.0 <= op["min_margin_nm"] < 0.01 * peak and op["near_limit_frac"] > 0.01
        assert fx["min_margin_nm"] > 0.5 * peak and fx["near_limit_frac"] == 0.0
    # a narrower pipe keeps the body on its walls more of the time (measured 0.90 vs 0.81 for
    # the open-space wave, 0.08 vs 0.00 for the tuned one)
    for name in ("fixed_open_space", "fixed"):
        assert s["1.4"][name]["wall"]["contact_frac"] > s["1.8"][name]["wall"]["contact_frac"] + 0.03
    assert len(list(tmp_path.glob("saturation_k*.png"))) == 6


def test_notebooks_are_percent_scripts():
    for p in (NB_DIR / "stability.py", NB_DIR / "saturation.py"):
        text = p.read_text()
        assert "format_name: percent" in text and "# %%" in text
    assert os.path.isdir(NB_DIR)
