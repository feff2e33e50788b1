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
    for rep in s.values():
        for r in rep.values():
            assert 0.0 <= r["sat"]["any_frac"] <= 1.0
            assert r["torque"]["min_margin_nm"] >= -1e-9
    assert len(list(tmp_path.glob("saturation_k*.png"))) == 6


def test_notebooks_are_percent_scripts():
    for p in (NB_DIR / "stability.py", NB_DIR / "saturation.py"):
        text = p.read_text()
        assert "format_name: percent" in text and "# %%" in text
    assert os.path.isdir(NB_DIR)
