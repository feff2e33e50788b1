"""refine_steering / scripts/steer_refine.py: another base's corrections under a run's curvature channel."""

import json

import numpy as np
import pytest
import torch

from _scripts import run_script
from snakeop.experiments.steer_dagger import distilled_training_set, refine_steering
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.policies import asset_checkpoint

torch.set_num_threads(1)


def _round(path, n_scenes=5, n=2, seed=0):
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    for i in range(n_scenes):
        summary = {"fixture": "elbow", "scene": {"clearance": 1.4 + 0.1 * i, "friction": 0.4}, "outcome": "jam",
                   "t_s": 1.0, "wall_s": 1.0}
        np.savez(path / f"scene_{i:05d}.npz", X=rng.normal(0, 0.3, (n, 12, 32, 96)).astype(np.float32),
                 B=(0.05 * rng.normal(size=(n, 32))).astype(np.float32), summary=json.dumps(summary))
    return path


def test_refine_continues_the_curvature_channel_over_another_base_with_the_clearance_head(tmp_path):
    rd = _round(tmp_path / "round0")
    base, init = asset_checkpoint("gano_w48_ocp"), asset_checkpoint("gano_w48_ocp_turns")
    s = refine_steering([rd], tmp_path / "out", base_operator=base, init_operator=init, epochs=1, clearance_head=True)
    ck = load_checkpoint(tmp_path / "out" / "operator")
    assert ck.config.steers and ck.config.clearance_head
    start = load_checkpoint(init).config
    assert ck.config.to_dict() | {"clearance_head": False} == start.to_dict()  # the run's architecture, plus the head
    data = ck.meta["extra"]["data"]
    assert (data["n_windows"], data["base_checkpoint"], data["init_operator"], data["refine_epochs"]) == (
        10, "gano_w48_ocp", "gano_w48_ocp_turns", 1)
    assert data["clearance_head"] is True and "val_clearance_mae" in s
    assert json.loads((tmp_path / "out" / "refine_summary.json").read_text())["best_epoch"] == s["best_epoch"]
    # the fields were recorded with the run's calibration, which the student keeps
    assert (tmp_path / "out" / "operator" / "calibration.json").read_text() == (init / "calibration.json").read_text()
    # its ΔA, Δφ, Δk targets were the base's own output, its b the expert's
    ds, _ = distilled_training_set([rd], base)
    with torch.no_grad():
        want = load_checkpoint(base).model.eval()(torch.from_numpy(ds.X)).numpy()
    np.testing.assert_allclose(ds.U[:, :3], want, atol=1e-6)


@pytest.mark.parametrize("case, needle", [
    ("rounds", "not a round directory"),
    ("base", "--base-operator"),
    ("plain_init", "no curvature channel"),
    ("epochs", "--epochs"),
    ("out", "--out"),
])
def test_script_refuses_in_one_line(case, needle, tmp_path):
    rd = _round(tmp_path / "round0", n_scenes=2, n=1)
    args = {"rounds": [str(rd)], "base": str(asset_checkpoint("gano_w48_ocp")),
            "init": str(asset_checkpoint("gano_w48_ocp_turns")), "out": str(tmp_path / "o"), "epochs": "1"}
    if case == "rounds":
        args["rounds"] = [str(tmp_path / "nowhere")]
    elif case == "base":
        args["base"] = str(tmp_path / "nothing")
    elif case == "plain_init":
        args["init"] = str(asset_checkpoint("gano_w48_ocp"))
    elif case == "epochs":
        args["epochs"] = "0"
    else:
        (tmp_path / "afile").write_text("x")
        args["out"] = str(tmp_path / "afile")
    r = run_script("steer_refine.py", "--rounds", *args["rounds"], "--base-operator", args["base"],
                   "--init-operator", args["init"], "--out", args["out"], "--epochs", args["epochs"])
    assert r.returncode == 2 and needle in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
    assert not (tmp_path / "o" / "operator").exists()
