"""The dataset card counts labels (fresh solves) apart from windows, per cell, exactly."""

import json

import numpy as np
import pytest

from snakeop.analysis.dataset_card import card_markdown, dataset_card
from snakeop.cli import main
from snakeop.core.errors import SpecError
from snakeop.core.spec import SnakeSpec
from snakeop.experiments.targets import scale_config, targets_schema
from snakeop.operator.dataset import DatasetWriter

SPEC = SnakeSpec()


def _episode(schema, *, fixture, kappa, mu, labels, executing, round_):
    """One chunk: ``labels`` = [(accepted, zero field?, margin m, solve s)], + executing windows."""
    n = len(labels) + executing
    out = {}
    for f in schema.fields:
        shape = (n, *f.shape)
        out[f.name] = (np.zeros(shape, bool) if f.dtype == "bool" else
                       np.array([b""] * n, dtype=f.dtype) if f.dtype.startswith("S") else np.zeros(shape, f.dtype))
    out["ctx_fixture"] = np.array([fixture.encode()] * n)
    out["ctx_clearance"][:] = kappa
    out["ctx_friction"][:] = mu
    out["dagger_round"][:] = round_
    for i, (acc, zero, margin, t) in enumerate(labels):
        out["accepted"][i] = acc
        out["target_u"][i, 0] = 0.0 if zero else -0.1
        out["target_u"][i, 1] = 0.0 if zero else 0.3
        out["check_progress_baseline_m"][i] = (0.05, 0.04)
        out["check_progress_label_m"][i] = 0.05 + margin
        out["solver_time_s"][i] = t
    out["executing_label"][len(labels):] = True
    out["on_policy"][:] = round_ > 0
    return out


def _write(path, episodes, round_, sensors=None):
    cfg = scale_config()
    schema = targets_schema(SPEC, cfg)
    with DatasetWriter(path, schema=schema, spec=SPEC.to_dict(), config=cfg.manifest_config(),
                       code_version="test") as w:
        for k, ep in enumerate(episodes):
            meta = {} if sensors is None or sensors[k] is None else {"sensor_condition": sensors[k]}
            w.write_chunk(k, _episode(schema, round_=round_, **ep), meta=meta)


def test_card_counts_labels_windows_and_cells(tmp_path):
    r0, r1 = tmp_path / "r0", tmp_path / "r1"
    _write(r0, [dict(fixture="straight", kappa=1.5, mu=0.45, executing=3,
                     labels=[(True, False, 0.02, 2.0), (True, True, 0.0, 3.0), (False, False, -0.01, 4.0)]),
                dict(fixture="elbow", kappa=1.1, mu=0.24, executing=0, labels=[(False, False, 0.0, 1.0)])], 0,
           sensors=["noisy", None])
    _write(r1, [dict(fixture="straight", kappa=1.55, mu=0.45, executing=0,
                     labels=[(True, False, 0.04, 2.0), (True, False, 0.06, 2.0)])], 1, sensors=["nominal"])
    card = dataset_card([r0, r1])
    a, b = card["datasets"]
    assert (a["n_scenes"], a["n_labels"], a["n_labels_accepted"], a["n_windows"]) == (2, 4, 2, 7)
    assert (a["n_corrections_accepted"], a["n_keep_nominal_accepted"]) == (1, 1)
    assert a["label_acceptance"] == 0.5 and a["n_windows_on_policy"] == 0
    assert a["solve_time_s"]["median"] == pytest.approx(2.5) and a["solve_time_s_total"] == pytest.approx(10.0)
    assert a["margin_m_accepted_corrections"]["n"] == 1
    assert a["margin_m_accepted_corrections"]["median"] == pytest.approx(0.02)
    assert b["dagger_round"] == 1 and b["n_windows_on_policy"] == 2
    assert b["margin_m_accepted_corrections"]["median"] == pytest.approx(0.05)
    t = card["total"]
    assert (t["n_scenes"], t["n_labels"], t["n_labels_accepted"], t["n_windows"]) == (3, 6, 4, 9)
    cells = {(c["fixture"], c["clearance_band"], c["friction"]): (c["labels"], c["accepted"]) for c in t["by_cell"]}
    assert cells == {("straight", "[1.4, 1.6)", "0.45"): (5, 4), ("elbow", "[1, 1.2)", "0.24"): (1, 0)}
    # per kind and sensor condition; "beat both": accepted corrections whose margin over the
    # better baseline passes the preset's 1 cm (0.02, 0.04, 0.06 do; the kept nominal does not)
    grp = {r["name"]: (r["scenes"], r["labels"], r["accepted"], r["beat_both_by_margin"]) for r in t["by_fixture"]}
    assert grp == {"straight": (2, 5, 4, 3), "elbow": (1, 1, 0, 0)}
    grp = {r["name"]: (r["scenes"], r["labels"], r["accepted"], r["beat_both_by_margin"])
           for r in t["by_sensor_condition"]}
    assert grp == {"noisy": (1, 3, 2, 1), "not recorded": (1, 1, 0, 0), "nominal": (1, 2, 2, 2)}
    assert t["n_corrections_beating_const_by_margin"] == 3
    assert a["delta_amplitude_rad_mid"] == pytest.approx([-0.1]) and a["delta_phase_rad_mid"] == pytest.approx([0.3])
    md = card_markdown(card, command="snakeop targets ...")
    assert "| **total** | | 3 | 6 | 4 | 66.7 |" in md
    assert "| straight | [1.4, 1.6) | 0.45 | 5 | 4 |" in md
    assert "| noisy | 1 | 3 | 2 | 66.7 | 1 |" in md and "| straight | 2 | 5 | 4 | 80.0 | 3 |" in md


def test_card_cli_writes_markdown_and_json_and_rejects_bad_input(tmp_path, capsys):
    r0 = tmp_path / "r0"
    _write(r0, [dict(fixture="tray", kappa=1.7, mu=0.32, executing=1, labels=[(True, False, 0.03, 2.0)])], 0)
    out = tmp_path / "card" / "README.md"
    assert main(["card", "--data", str(r0), "--out", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["total"]["n_labels"] == 1
    assert "| tray | >= 1.6 | 0.32 | 1 | 1 |" in out.read_text()
    capsys.readouterr()
    assert main(["card", "--data", str(tmp_path / "nope"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a readable teacher dataset" in err
    with pytest.raises(SpecError):
        dataset_card([])
