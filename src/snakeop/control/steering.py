"""The baseline steering policy: the head's wall-pressure imbalance sets the travelling bend b_0.

Rule (no vision, proprioception only). At the first ``n_head_links`` instrumented links
(the head's pressure strips), the load imbalance

    m = (sum p_left - sum p_right) / (sum p_left + sum p_right + p_ref)

is low-passed with a time constant of ``filter_cycles`` gait periods (one period
averages the wave's alternating wall contacts, so what is left is the side the head is
pushed against), and

    b_0 = sign * gain_rad * m_filtered,

bounded by ``CorrectionBounds.head_offset_rad`` and its rate in the pipeline, which
carries b_0 down the body as it advances (`snakeop.serpenoid.steering`). The bend that
the passage forces on the head is thereby handed to every following joint where the
head met it. ``p_ref`` keeps a graze (a few newtons on one side only) from reading as a
full imbalance. Sign: in the rig's convention a positive joint angle turns the body
right (clockwise seen from above) when it advances head first; a head pushed against its
left strips is on the outer wall of a right-hand bend, so ``sign = +1``: more load on
the left -> positive b_0 -> turn right, away from that wall.

It never changes amplitude, phase or stiffness (that is the nominal gait's and the
other channels' job): it is the turning channel's baseline. Tuning (`tune_steering`):
the gain over a small stated grid on elbow scenes at κ 1.6 and 1.8 (training seeds),
ranked by success, then by mean centreline progress; the result is in
docs/design.md ("Turning") with the command that reproduces it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.nominal import shipped_nominal
from snakeop.control.pipeline import GaitPipeline
from snakeop.core.config import ConfigMixin
from snakeop.core.contract import Corrections, Observation, SceneInfo
from snakeop.core.errors import SpecError, check_nonnegative, check_positive
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.serpenoid.steering import STEERING_SLIP_FACTOR  # noqa: F401 - re-exported: the baseline's tuned value

__all__ = ["SteeringGains", "SteeringPolicy", "steering", "TRAINING_ELBOWS", "EVAL_ELBOWS",
           "tune_steering", "compare_with_fixed", "STEERING_SLIP_FACTOR"]


@dataclass(frozen=True)
class SteeringGains(ConfigMixin):
    """Settings of the pressure-imbalance steering rule (see the module).

    Attributes:
        gain_rad: b_0 per unit filtered imbalance (rad), >= 0.
        filter_cycles: low-pass time constant in gait periods, > 0.
        p_ref_n: load added to the denominator (N), >= 0.
        n_head_links: how many instrumented links (from the head) count, >= 1.
        sign: +1 (more load on the left turns right) or -1.
    """

    # re-tuned around the shipped nominal (module docstring): 51 traversals on TRAINING_ELBOWS
    gain_rad: float = 2.7
    filter_cycles: float = 1.0
    p_ref_n: float = 2.0
    n_head_links: int = 2
    sign: int = 1

    def __post_init__(self) -> None:
        check_nonnegative("gain_rad", self.gain_rad)
        check_positive("filter_cycles", self.filter_cycles)
        check_nonnegative("p_ref_n", self.p_ref_n)
        if not isinstance(self.n_head_links, int) or isinstance(self.n_head_links, bool) or self.n_head_links < 1:
            raise SpecError(f"n_head_links={self.n_head_links!r} must be a positive integer")
        if self.sign not in (1, -1):
            raise SpecError(f"sign={self.sign!r} must be +1 or -1")


class SteeringPolicy:
    """The rule above as a policy for the shared `GaitPipeline` (not privileged)."""

    name = "steering"
    privileged = False

    def __init__(self, gains: SteeringGains = SteeringGains()) -> None:
        self.gains = gains

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        sp = info.spec
        sides = tuple(sp.sensors.pressure_strip_sides)
        if "left" not in sides or "right" not in sides:
            raise SpecError(f"steering needs left and right pressure strips, the spec has {sides}")
        n_inst = len(sp.instrumented_links)
        k = min(self.gains.n_head_links, n_inst)
        ns = len(sides)
        self._left = np.array([j * ns + sides.index("left") for j in range(k)])
        self._right = np.array([j * ns + sides.index("right") for j in range(k)])
        self._zeros = np.zeros(sp.n_joints)
        period_s = (info.nominal.period_s if info.nominal is not None else 1.0 / sp.gait.frequency_hz)
        self._alpha = min(1.0, sp.control_period_s / (self.gains.filter_cycles * period_s))
        self._p_max = sp.sensors.max_safe_skin_load_n
        self.imbalance = 0.0

    def __call__(self, obs: Observation) -> Corrections:
        g = self.gains
        p = np.clip(np.nan_to_num(np.asarray(obs.pressure, dtype=float), nan=0.0, posinf=0.0, neginf=0.0),
                    0.0, self._p_max)
        pl, pr = float(p[self._left].sum()), float(p[self._right].sum())
        m = (pl - pr) / (pl + pr + g.p_ref_n) if pl + pr + g.p_ref_n > 0.0 else 0.0
        self.imbalance += self._alpha * (m - self.imbalance)
        return Corrections(self._zeros, self._zeros, self._zeros, head_offset_rad=g.sign * g.gain_rad * self.imbalance)

    def get_state(self) -> dict:
        return {"imbalance": self.imbalance}

    def set_state(self, state: dict) -> None:
        self.imbalance = float(state["imbalance"])




def steering(spec=None, *, gains: SteeringGains | dict = SteeringGains(), **kw) -> GaitPipeline:
    """The steering baseline behind the shared pipeline (``kw``: `GaitPipeline` options)."""
    kw.setdefault("name", "steering")
    kw.setdefault("slip_factor", STEERING_SLIP_FACTOR)
    g = gains if isinstance(gains, SteeringGains) else SteeringGains.from_dict(gains)
    return GaitPipeline(SteeringPolicy(g), **kw)


# ---- tuning --------------------------------------------------------------------------
#: Training elbows (seeds 20 001+, disjoint from campaign designs and from the impedance
#: baseline's validation seeds): 90° bends of radius 0.5–0.6 m that start at the head.
TRAINING_ELBOWS = (
    SceneParams(fixture="elbow", clearance=1.6, friction=0.45, length_m=1.2, bend_radius_m=0.5, seed=20_001),
    SceneParams(fixture="elbow", clearance=1.8, friction=0.45, length_m=1.2, bend_radius_m=0.5, seed=20_002),
    SceneParams(fixture="elbow", clearance=1.7, friction=0.32, length_m=1.2, bend_radius_m=0.6, seed=20_003),
)

def _trial(controller, params: SceneParams, time_limit_s: float) -> dict:
    tr = run_traversal(Rig(build_scene(params), seed=params.seed), controller,
                       config=LoopConfig(time_limit_s=time_limit_s, log_sensors=False), seed=params.seed)
    return {"outcome": tr.meta["outcome"], "progress_m": float(tr.log["head_s"][-1]),
            "max_progress_m": float(np.max(tr.log["head_s"])), "t_s": float(tr.log["t"][-1])}


#: Held-out elbows for the report (seeds 20 101+): other clearances, radii and liners.
EVAL_ELBOWS = (
    SceneParams(fixture="elbow", clearance=1.6, friction=0.56, length_m=1.2, bend_radius_m=0.55, seed=20_101),
    SceneParams(fixture="elbow", clearance=1.7, friction=0.45, length_m=1.2, bend_radius_m=0.5, seed=20_102),
    SceneParams(fixture="elbow", clearance=1.8, friction=0.32, length_m=1.2, bend_radius_m=0.6, seed=20_103),
    SceneParams(fixture="elbow", clearance=1.65, friction=0.45, length_m=1.2, bend_radius_m=0.65, seed=20_104),
)


def compare_with_fixed(*, gains: SteeringGains = SteeringGains(), slip_factor: float | None = None,
                       scenes=EVAL_ELBOWS, nominal=None, time_limit_s: float = 40.0) -> dict:
    """Steering vs the fixed gait (same nominal, same pipeline; None: the shipped gait) on ``scenes``."""
    nominal = shipped_nominal() if nominal is None else nominal
    kw = {} if slip_factor is None else {"slip_factor": float(slip_factor)}
    fixed = [_trial(GaitPipeline(_Zero(), nominal=nominal, name="fixed"), p, time_limit_s) for p in scenes]
    steer = [_trial(steering(gains=gains, nominal=nominal, **kw), p, time_limit_s) for p in scenes]
    return {"scenes": [p.to_dict() for p in scenes], "time_limit_s": time_limit_s,
            "fixed": _summary(fixed), "steering": _summary(steer)}


def _summary(trials: list[dict]) -> dict:
    return {"trials": trials, "success_rate": float(np.mean([t["outcome"] == "success" for t in trials])),
            "mean_progress_m": float(np.mean([t["progress_m"] for t in trials]))}


def tune_steering(*, gains_rad=(0.9, 1.8, 2.7), slip_factors=(0.07, 0.1, 0.15),
                  scenes=TRAINING_ELBOWS, nominal=None, time_limit_s: float = 40.0) -> dict:
    """Grid over ``gains_rad`` × ``slip_factors`` plus the fixed gait on the same scenes.

    Budget: len(gains) × len(slip_factors) × len(scenes) traversals of ≤ ``time_limit_s``.
    Ranked by success rate, then mean final progress. Runs serially (single thread).
    ``nominal`` None: the shipped tuned gait, the one the registered baseline corrects.
    """
    nominal = shipped_nominal() if nominal is None else nominal
    fixed = [_trial(GaitPipeline(_Zero(), nominal=nominal, name="fixed"), p, time_limit_s) for p in scenes]
    rows = []
    for g in gains_rad:
        for sf in slip_factors:
            gains = SteeringGains(gain_rad=float(g))
            r = [_trial(steering(gains=gains, nominal=nominal, slip_factor=float(sf)), p, time_limit_s)
                 for p in scenes]
            rows.append({"gains": asdict(gains), "slip_factor": float(sf), **_summary(r)})
    rows.sort(key=lambda d: (d["success_rate"], d["mean_progress_m"]), reverse=True)
    return {"budget_traversals": len(gains_rad) * len(slip_factors) * len(scenes), "time_limit_s": time_limit_s,
            "scenes": [p.to_dict() for p in scenes], "nominal": nominal.to_dict(),
            "fixed": _summary(fixed),
            "best": rows[0], "all": rows}


class _Zero(SteeringPolicy):
    """b_0 = 0 through the same pipeline: the fixed gait of the tuning study."""

    name = "fixed"

    def __init__(self) -> None:
        super().__init__(SteeringGains(gain_rad=0.0))


if __name__ == "__main__":  # python -m snakeop.control.steering [tune|compare]: JSON on stdout
    import json
    import sys

    what = sys.argv[1] if len(sys.argv) > 1 else "tune"
    print(json.dumps(tune_steering() if what == "tune" else compare_with_fixed(), indent=1))
