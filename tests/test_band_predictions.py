"""scripts/band_predictions.py: per-κ-band means of labels and predictions, on designed numbers."""

import subprocess
import sys

import numpy as np
import pytest

from _scripts import ROOT, load_script


def _module():
    return load_script("band_predictions.py")


def test_band_rows_on_designed_numbers():
    mod = _module()
    # 4 windows at κ 1.4 (two ask for a longer wave), 2 at κ 1.6; a prediction that is
    # the label + 0.1 rad of phase everywhere
    kappa = np.array([1.4, 1.4, 1.4, 1.4, 1.6, 1.6])
    U = np.zeros((6, 3, 5))
    U[:, 1] = np.array([0.2, 0.1, 0.0, -0.1, 0.3, 0.3])[:, None]
    U[:, 0] = -0.02
    P = U.copy()
    P[:, 1] += 0.1
    rows = {tuple(r["kappa"]): r for r in mod._band_rows(U, P, kappa)}
    assert set(rows) == {(1.38, 1.45), (1.55, 1.7)}  # empty bands are left out
    r = rows[(1.38, 1.45)]
    assert r["n"] == 4 and r["label_dphi"] == pytest.approx(0.05) and r["pred_dphi"] == pytest.approx(0.15)
    assert r["label_longer_share"] == 0.5 and r["pred_longer_share"] == 0.75
    assert r["label_dA"] == pytest.approx(-0.02) == r["pred_dA"]
    assert "pred_dphi" not in mod._band_rows(U, None, kappa)[0]


@pytest.mark.parametrize("extra, msg", [(["--out", "/no/such/dir/b.json"], "folder does not exist"),
                                        ([], "missing file config.json")])
def test_bad_arguments_are_one_line(tmp_path, extra, msg):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "band_predictions.py"), "--data", str(tmp_path),
                        "--checkpoint", str(tmp_path / "missing"), *extra], capture_output=True, text=True,
                       cwd=ROOT, env={"PYTHONPATH": str(ROOT / "src")}, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert msg in r.stderr.lower()
