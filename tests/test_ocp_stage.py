"""The OCP stage in the labels-at-scale path: proposals in the MuJoCo pool, the two-stage
teacher, its dataset option, and the stage-by-stage comparison on the default path's states."""

from dataclasses import replace
from functools import partial

import numpy as np
import pytest
from _replay import replay_check, settled_state
from _scripts import run_script

from snakeop.core.bounds import CorrectionBounds
from snakeop.core.spec import SnakeSpec, SpecError
from snakeop.experiments.ocp_stage import STAGES, StageComparison, field_spread, summarise_stages
from snakeop.experiments.targets import GRID_TEACHER, TargetsConfig, generate_episode, scale_config
from snakeop.mpc_baselines.field_basis import FieldBasis
from snakeop.mpc_baselines.ocp import InfeasibleState
from snakeop.mpc_baselines.proposed import PROPOSER_OCP, ProposedGridTeacher
from snakeop.mpc_baselines.teacher import ShootingTeacher, bound_coefs


class _Quadratic(ShootingTeacher):
    """The grid teacher's choice logic on a known objective: J(c) = 0.1 − |c − c*|² / 100 (no MuJoCo)."""

    def __init__(self, target):
        self.config = GRID_TEACHER
        self.basis = FieldBasis()
        self.bounds = CorrectionBounds()
        self.target = np.asarray(target, float)

    def _objective(self, state, C):
        J = 0.1 - np.sum((C - self.target) ** 2, axis=(1, 2)) / 100.0
        return J, J


def _field(**kw):
    """Coefficients (3, 3) from keywords ``c<channel><degree>``."""
    c = np.zeros((3, 3))
    for k, v in kw.items():
        c[int(k[1]), int(k[2])] = v
    return c


def test_a_better_proposal_is_chosen_and_the_rule_still_prefers_the_least_correction():
    # varies along the body: the best grid field (ΔA coefficient 0.375, the rest 0) is 20.6 mm/s
    # worse, T at half its size 5.4 mm/s worse (beyond the 4 mm/s near-optimal tolerance)
    target = _field(c00=0.3, c01=0.6, c11=-1.3)
    t = _Quadratic(target)
    alone = t.solve(None, check=False)
    assert alone.extra["source"].startswith("grid")
    assert not np.any(alone.coefs[:, 1:])  # the grid holds constant fields only
    withp = t.solve(None, check=False, proposals=target[None])
    np.testing.assert_allclose(withp.coefs, target)
    assert withp.extra["source"] == "proposal"
    assert withp.extra["best_objective"] == pytest.approx(0.1)
    # a proposal worse than the grid's best changes nothing
    again = t.solve(None, check=False, proposals=_field(c00=1.0, c10=1.0)[None])
    np.testing.assert_array_equal(again.coefs, alone.coefs)
    # the shrink step applies to a proposal too: the optimum at 0.6 P, so 0.5 P (0.25 mm/s
    # short of it) is near-optimal and smaller than P (4.0 mm/s short); zero is 9 mm/s short
    P = _field(c01=0.8, c02=0.5, c11=1.2, c21=0.3, c22=0.3)
    half = _Quadratic(0.6 * P).solve(None, check=False, proposals=P[None])
    np.testing.assert_allclose(half.coefs, 0.5 * P)
    assert half.extra["source"] == "proposal+shrink"


def test_proposals_are_bounded_and_refused_when_malformed():
    big = _field(c00=5.0)  # ΔA 1.5 rad, beyond the 0.45 rad bound
    t = _Quadratic(big)
    r = t.solve(None, check=False, proposals=big[None])
    np.testing.assert_allclose(r.coefs, bound_coefs(big, t.basis, t.bounds))
    for bad in (np.zeros((3, 3)), np.zeros((1, 3, 4)), np.full((1, 3, 3), np.nan)):
        with pytest.raises(ValueError, match="proposals"):
            t.solve(None, check=False, proposals=bad)


def test_a_zero_proposal_leaves_the_mujoco_grid_label_unchanged():
    scene, state = settled_state("straight", 1.6)
    grid = ShootingTeacher(scene, config=GRID_TEACHER, bounds=CorrectionBounds())
    a = grid.solve(state, check=False)
    b = grid.solve(state, check=False, proposals=np.zeros((1, 3, 3)))  # the nominal is in the grid already
    np.testing.assert_array_equal(a.coefs, b.coefs)
    assert b.extra["best_objective"] == a.extra["best_objective"]


def test_two_stage_teacher_records_both_stages_and_is_never_worse_than_the_grid():
    scene, state = settled_state("straight", 1.4)
    two = ProposedGridTeacher(scene, config=GRID_TEACHER, bounds=CorrectionBounds(),
                              nominal_stiffness_nm_per_rad=state.nominal_stiffness_nm_per_rad)
    grid_only = two.chooser.solve(state, check=False)
    r = two.solve(state)
    o = r.extra["ocp"]
    assert r.teacher == "grid+ocp" and o["status"] == "solved" and o["iterations"] >= 1
    assert r.solve_time_s > o["solve_time_s"] > 0
    # the pool only grows: the label is near-optimal against the grid's best too
    assert r.objective >= grid_only.extra["best_objective"] - GRID_TEACHER.near_opt_tol_m_s - 1e-12
    assert r.extra["best_objective"] >= grid_only.extra["best_objective"] - 1e-12
    assert r.extra["source"].split("+")[0] in ("grid", "proposal")
    # its check is what an independent replay says (the module's rule with the 1 cm margin)
    tc = GRID_TEACHER
    rep = replay_check(scene, state, r.coefs, tc.check_factor * tc.horizon_s, tc.const_amp_grid)
    assert r.check.progress_label == pytest.approx(rep["label"], abs=3e-3)
    assert r.check.progress_nominal == pytest.approx(rep["nominal"], abs=3e-3)
    # a state the smooth model cannot hold gives no proposal: the grid labels alone
    def infeasible(*a, **k):
        raise InfeasibleState("infeasible scene/state: a body point lies 38.2 mm inside a wall")

    two.proposer.solve = infeasible
    alone = two.solve(state, check=False)
    np.testing.assert_array_equal(alone.coefs, grid_only.coefs)
    assert alone.extra["ocp"]["status"].startswith("failed: infeasible")
    assert alone.extra["source"].startswith("grid")
    with pytest.raises(ValueError, match="steps"):
        ProposedGridTeacher(scene, config=GRID_TEACHER, steps=(0.0,))
    with pytest.raises(ValueError, match="bend"):
        ProposedGridTeacher(scene, config=GRID_TEACHER, ocp=replace(PROPOSER_OCP, bend=True))


def test_targets_config_names_the_two_stage_teacher_and_old_manifests_resume():
    assert "ocp" not in scale_config().manifest_config()  # datasets written before the option resume
    cfg = scale_config(teacher="grid+ocp")
    assert "ocp" not in cfg.manifest_config()
    assert scale_config(teacher="grid+ocp", ocp=PROPOSER_OCP).manifest_config()["ocp"]["method"] == "single_shooting"
    with pytest.raises(SpecError, match="ocp config"):
        scale_config(ocp=PROPOSER_OCP)  # the MuJoCo teacher has no OCP
    with pytest.raises(SpecError, match="grid\\+ocp"):
        TargetsConfig(teacher="oracle")


def _tiny(**kw):
    return scale_config(n_episodes=1, seed=31, solves_per_episode=1, warmup_s=(1.0, 1.2),
                        fixtures=("straight",), clearance_range=(1.4, 1.5), noisy_prob=0.0, **kw)


def test_stage_comparison_follows_the_default_paths_labels_draw_for_draw():
    spec = SnakeSpec()
    task = {"config": _tiny(), "episode": 0, "spec": spec.to_dict()}
    plain = generate_episode(task)
    log = []
    staged = generate_episode({**task, "teacher_factory": partial(StageComparison, log=log)})
    assert "teacher_log" not in plain and "teacher_log" not in staged  # the log is the factory's, not the path's
    # the same states and the same (grid) labels: the comparison visits the default path's states
    assert len(plain["samples"]) == len(staged["samples"])
    for a, b in zip(plain["samples"], staged["samples"]):
        np.testing.assert_array_equal(a["target_u"], b["target_u"])
        np.testing.assert_array_equal(a["obs_q"], b["obs_q"])
    (row,) = log
    assert set(row) == set(STAGES)
    u = FieldBasis().field(np.asarray(row["grid"]["coefs"]), np.linspace(0, 1, 32)).astype(np.float32)
    np.testing.assert_array_equal(u, plain["samples"][0]["target_u"])
    assert row["ocp+polish"]["lambda"] in (0.0, 0.25, 0.5, 0.75, 1.0)
    assert row["grid+ocp"]["source"] is not None
    # and a dataset run with the two-stage teacher labels with it
    cfg = _tiny(teacher="grid+ocp")
    two = generate_episode({"config": cfg, "episode": 0, "spec": spec.to_dict()})
    assert two["samples"][0]["solver_time_s"] > 0
    u2 = FieldBasis().field(np.asarray(row["grid+ocp"]["coefs"]), np.linspace(0, 1, 32)).astype(np.float32)
    np.testing.assert_allclose(two["samples"][0]["target_u"], u2, atol=1e-6)


def _row(label, nominal, const, accepted, coefs, source=None, status="solved", lam=None):
    r = {"coefs": coefs, "spread": field_spread(FieldBasis(), np.asarray(coefs)), "solve_time_s": 1.0,
         "status": status, "source": source,
         "check": {"accepted": accepted, "label_m": label, "nominal_m": nominal, "best_const_m": const}}
    if lam is not None:
        r["lambda"] = lam
    return r


def test_summary_counts_by_the_stated_definitions():
    const_field = _field(c10=0.5).tolist()
    varying = _field(c11=0.5).tolist()  # Δφ spans 2 × 0.5 × 0.8 = 0.8 rad along the body
    zero = np.zeros((3, 3)).tolist()
    labels = [
        {"grid": _row(0.10, 0.05, 0.06, True, const_field, "grid"),
         "ocp": _row(0.12, 0.05, 0.06, True, varying), "ocp+polish": _row(0.12, 0.05, 0.06, True, varying, lam=1.0),
         "grid+ocp": _row(0.12, 0.05, 0.06, True, varying, "proposal")},
        {"grid": _row(0.05, 0.05, 0.055, True, zero, "grid+shrink"),
         "ocp": _row(0.02, 0.05, 0.055, False, varying, status="failed: x"),
         "ocp+polish": {**_row(0.05, 0.05, 0.055, False, zero, status="failed: x"), "no_label": True},
         "grid+ocp": _row(0.05, 0.05, 0.055, True, zero, "grid+shrink")},
    ]
    s = summarise_stages([{"labels": labels}])["stages"]
    assert s["grid"]["accepted"] == 1.0 and s["grid"]["keeps_nominal"] == 0.5
    assert s["grid"]["beats_both_1cm"] == 0.5  # 0.10 > 0.06 + 0.01; the zero label does not
    assert s["grid"]["mean_margin_m"] == pytest.approx((0.04 - 0.005) / 2)
    assert s["grid"]["varies_along_body"] == 0.0 and s["grid"]["mean_spread_dphi_rad"] == 0.0
    assert s["ocp"]["varies_along_body"] == 1.0 and s["ocp"]["mean_spread_dphi_rad"] == pytest.approx(0.8)
    assert s["ocp"]["ocp_converged"] == 0.5 and s["ocp"]["n_accepted"] == 1
    assert s["ocp+polish"]["mean_lambda"] == 1.0 and s["ocp+polish"]["no_label"] == 0.5
    assert s["grid+ocp"]["mean_label_minus_grid_m"] == pytest.approx(0.01)  # (0.02 + 0) / 2
    assert s["grid+ocp"]["better_than_grid_1cm"] == 0.5 and s["grid+ocp"]["worse_than_grid_1cm"] == 0.0
    assert s["ocp"]["worse_than_grid_1cm"] == 0.5  # 0.02 against 0.05
    g = s["grid+ocp"]
    assert g["from_proposal"] == 0.5 and g["label_differs_from_grid"] == 0.5
    assert g["accepted_added"] == 0 and g["accepted_lost"] == 0
    assert summarise_stages([])["n_labels"] == 0



@pytest.mark.parametrize("args, needle", [
    (["--episodes", "0"], "--episodes"),
    (["--workers", "0"], "--workers"),
    (["--summary", "SUMMARY_IS_DIR"], "is a directory"),
    (["--out", "OUT_IS_FILE"], "is a file"),
])
def test_ocp_stage_script_refuses_in_one_line_before_any_work(args, needle, tmp_path):
    (tmp_path / "f").write_text("x")
    args = [str(tmp_path) if a == "SUMMARY_IS_DIR" else str(tmp_path / "f") if a == "OUT_IS_FILE" else a
            for a in args]
    out = [] if "--out" in args else ["--out", str(tmp_path / "o")]
    r = run_script("ocp_stage.py", *out, *args)
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and needle in r.stderr, r.stderr
    assert not list(tmp_path.glob("o/ep_*.json"))


def test_targets_cli_labels_with_the_two_stage_teacher(tmp_path, capsys):
    from snakeop.cli import main
    from snakeop.operator.dataset import DatasetReader

    out = tmp_path / "ds"
    assert main(["targets", "--preset", "scale", "--teacher", "grid+ocp", "--episodes", "1", "--solves", "1",
                 "--clearance-range", "1.4,1.5", "--seed", "31", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    rd = DatasetReader(str(out))
    assert rd.config["teacher"] == "grid+ocp"
    a = rd.arrays(["solver_time_s", "target_u"], accepted_only=False)
    assert len(a["target_u"]) >= 1 and np.all(a["solver_time_s"] > 0)


@pytest.mark.parametrize("name", ["gano_w48_ocp", "recurrent_ocp", "gano_w48_ocp_kappa"])
def test_shipped_two_stage_students_record_their_data_and_beat_the_trivial_predictors(name):
    import json

    from snakeop.control.nominal import shipped_nominal
    from snakeop.operator.checkpoint import load_checkpoint
    from snakeop.operator.policies import asset_checkpoint

    spec = SnakeSpec()
    ck = load_checkpoint(asset_checkpoint(name), spec=spec)
    data = json.loads((asset_checkpoint(name) / "config.json").read_text())["extra"]["data"]
    # the card's counts (docs/analysis/ocp_ab_card.md): 200 scenes drawn, 833 accepted labels, 2 680 windows
    assert data["datasets"] == ["ocp_ab/grid_ocp"] and data["n_labels"] == 833 and data["n_windows"] == 2680
    assert data["ablation"] == "none" and data.get("phase", "joint") == "joint"
    assert ck.config.window >= spec.control_hz * 2 * np.pi / shipped_nominal().omega_rad_s  # a gait cycle
    val = json.loads((asset_checkpoint(name).parent / "validation.json").read_text())[name]
    assert val["data"] == data and val["kind"] == ck.kind
    b = val["val_baselines"]
    assert val["val_fit"] < b["nearest_kappa"]["fit"] and val["val_fit"] < b["constant_mean"]["fit"] < b["zero"]["fit"]
    assert b["nearest_kappa"]["rmse_dk"] > 0.1  # the two-stage labels carry Δk, which the grid never labels
