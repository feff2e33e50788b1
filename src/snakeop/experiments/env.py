"""Gymnasium environment ``snakeop/SnakeConfined-v0``: the rig behind the standard RL API.

Observations are the proprioceptive sensor streams (a `Dict` space: encoders, motor
currents, link accelerometers flattened, pressure strips); ground truth goes to
``info`` only. Actions, by ``action_mode``:

* ``"gait"`` (default): normalised corrections in [-1, 1] of the nominal serpenoid,
  (ΔA, Δφ, Δk) per joint, scaled by the one `CorrectionBounds` and sent through the
  deployed `GaitPipeline` (supervisor, Eq. 3 with a phase accumulator, impedance map,
  OSQP projection): an agent trained here meets exactly the pipeline campaigns evaluate;
* ``"joint"``: raw joint targets as a fraction of the joint limit, and stiffness as a
  position in [-1, 1] of the log stiffness range (no pipeline: low-level research only).

Reward: centreline progress of the head per step (m) minus ``energy_weight`` times
the electrical energy of the step (J). Episodes terminate on the referee's success,
jam or abort (`snakeop.control.referee`, the loop's own rule) and are truncated at the
time limit. Seeded and deterministic: the same seed gives the same episode bit for bit.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import matplotlib
import numpy as np
from gymnasium import spaces

from snakeop.control.pipeline import GaitPipeline
from snakeop.control.referee import Referee, RefereeConfig
from snakeop import ENV_ID
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.config import known_kwargs
from snakeop.core.contract import Command, Corrections, Observation, SceneInfo
from snakeop.core.errors import SpecError, check_choice, check_nonnegative
from snakeop.core.spec import SnakeSpec
from snakeop.dynamics.render import draw_scene
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.serpenoid import SerpenoidParams

__all__ = ["SnakeConfinedEnv", "ENV_ID", "register"]



class _ActionPolicy:
    """The agent's last action, scaled by the bounds, as the pipeline's policy."""

    name = "agent"
    privileged = False

    def __init__(self, bounds: CorrectionBounds) -> None:
        self.bounds = bounds
        self.action = None

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.n = info.spec.n_joints
        self.action = np.zeros(3 * self.n)

    def __call__(self, obs: Observation) -> Corrections:
        n, a = self.n, self.action
        ba, bp, bk = self.bounds.magnitudes
        return Corrections(a[:n] * ba, a[n:2 * n] * bp, a[2 * n:] * bk)

    def get_state(self) -> dict:
        return {"action": self.action.copy()}

    def set_state(self, state: dict) -> None:
        self.action = state["action"].copy()


class SnakeConfinedEnv(gym.Env):
    """The confined-space rig as a Gymnasium environment (see the module docstring).

    Args:
        scene: `SceneParams` or a mapping of its fields (unknown keys are errors).
        spec: the robot (default `SnakeSpec()`).
        nominal: the nominal gait the corrections are around (default: the shipped tuned gait,
            `snakeop.control.nominal.shipped_nominal`).
        bounds: correction bounds (the one bounds object; default `CorrectionBounds()`).
        action_mode: ``"gait"`` or ``"joint"``.
        time_limit_s, jam_window_s, jam_eps_m: the referee's settings.
        energy_weight: reward weight of electrical energy (1/J), >= 0.
        disturbances: rig disturbances.
        supervisor, projection: the pipeline's safety layers (gait mode; on by default).
        render_mode: None or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, *, scene: SceneParams | dict | None = None, spec: SnakeSpec | None = None,
                 nominal: SerpenoidParams | None = None, bounds: CorrectionBounds | None = None,
                 action_mode: str = "gait", time_limit_s: float = 60.0, jam_window_s: float = 10.0,
                 jam_eps_m: float = 0.02, energy_weight: float = 1e-4, disturbances=(),
                 supervisor: bool = True, projection: bool = True, render_mode: str | None = None) -> None:
        check_choice("action_mode", action_mode, ("gait", "joint"))
        check_choice("render_mode", render_mode, (None, "rgb_array"))
        self.referee_config = RefereeConfig(time_limit_s=time_limit_s, jam_window_s=jam_window_s,
                                            jam_eps_m=jam_eps_m)
        self.energy_weight = check_nonnegative("energy_weight", energy_weight)
        if spec is not None and not isinstance(spec, SnakeSpec):
            raise SpecError(f"spec must be a SnakeSpec, got {type(spec).__name__}")
        self.spec_ = spec or SnakeSpec()
        if isinstance(scene, SceneParams):
            params = scene
        elif scene is None or isinstance(scene, dict):
            params = SceneParams(**known_kwargs(SceneParams, scene or {}))
        else:
            raise SpecError(f"scene must be SceneParams or a mapping, got {type(scene).__name__}")
        self.scene = build_scene(params, self.spec_)
        self.rig = Rig(self.scene, disturbances=disturbances)
        self.action_mode = action_mode
        self.time_limit_s = float(time_limit_s)
        self.bounds = bounds or CorrectionBounds()
        self.render_mode = render_mode
        self._policy = _ActionPolicy(self.bounds)
        self.pipeline = GaitPipeline(self._policy, nominal=nominal, bounds=self.bounds, supervisor=supervisor,
                                     projection=projection, name="agent")
        sp = self.spec_
        nj, nl, ns = sp.n_joints, sp.n_links, len(sp.strip_names)
        f64 = np.float64
        inf = np.inf
        self.observation_space = spaces.Dict({
            "q": spaces.Box(-inf, inf, (nj,), f64),
            "qd": spaces.Box(-inf, inf, (nj,), f64),
            "current": spaces.Box(-inf, inf, (nj,), f64),
            "accel": spaces.Box(-inf, inf, (3 * nl,), f64),
            "pressure": spaces.Box(0.0, sp.sensors.max_safe_skin_load_n, (ns,), f64),
            "module_ok": spaces.MultiBinary(nl),
        })
        n_act = 3 * nj if action_mode == "gait" else 2 * nj
        self.action_space = spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self._obs_raw = None

    # ---- helpers --------------------------------------------------------------------
    def _obs(self, o) -> dict[str, np.ndarray]:
        return {"q": o.q.astype(np.float64), "qd": o.qd.astype(np.float64), "current": o.current.astype(np.float64),
                "accel": o.accel.reshape(-1).astype(np.float64), "pressure": o.pressure.astype(np.float64),
                "module_ok": o.module_ok.astype(np.int8)}

    def _check_action(self, action) -> np.ndarray:
        shape = self.action_space.shape
        try:
            a = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            raise SpecError(f"action must be a float array of shape {shape}, got {type(action).__name__}") from None
        if a.shape != shape:
            raise SpecError(f"action must have shape {shape} ({self.action_mode} mode), got {a.shape}")
        if not np.isfinite(a).all():
            raise SpecError(f"action holds NaN/inf at indices {np.flatnonzero(~np.isfinite(a)).tolist()[:10]}")
        return np.clip(a, -1.0, 1.0)

    def _command(self, a: np.ndarray) -> Command:
        sp, act = self.spec_, self.spec_.actuator
        if self.action_mode == "gait":
            self._policy.action = a
            return self.pipeline.step(self._obs_raw)
        nj = sp.n_joints
        lo, hi = act.stiffness_range_nm_per_rad
        q = a[:nj] * sp.joint_limit_rad
        k = np.exp(math.log(lo) + 0.5 * (a[nj:] + 1.0) * (math.log(hi) - math.log(lo)))
        c = np.full(nj, act.damping_nms_per_rad)
        return Command(q_target=q, stiffness=np.clip(k, lo, hi), damping=c)

    # ---- gym API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        s = int(self.np_random.integers(0, 2**31 - 1)) if seed is None else int(seed)
        self._obs_raw = self.rig.reset(seed=s)
        if self.action_mode == "gait":
            self.pipeline.reset(SceneInfo(spec=self.spec_), seed=s)
        self._referee = Referee(self.referee_config, exit_s=self.rig.exit_distance_m, dt=self.spec_.control_period_s)
        self._s = 0.0
        return self._obs(self._obs_raw), {"head_s": 0.0}

    def step(self, action):
        a = self._check_action(action)
        cmd = self._command(a)
        e0 = self.rig.energy_j
        s0 = self._s
        self.rig.apply(cmd)
        self._obs_raw = self.rig.observe()
        tr = self.rig.truth()
        s = float(tr["head_s"])
        self._s = s
        reward = (s - s0) - self.energy_weight * (self.rig.energy_j - e0)
        verdict = self._referee.update(s, abort=bool(cmd.info.get("abort")))
        terminated = verdict in ("success", "jam", "abort")
        truncated = verdict == "timeout"
        info = {"head_s": s, "outcome": verdict, "success": verdict == "success", "jam": verdict == "jam",
                "head_lat": tr["head_lat"], "wall_force": tr["wall_force"], "slip_speed": tr["slip_speed"]}
        return self._obs(self._obs_raw), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # after selecting the headless backend

        fig, ax = plt.subplots(figsize=(6, 3))
        draw_scene(ax, self.scene, self.rig.link_poses())
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return img


def register() -> None:
    """Register ``snakeop/SnakeConfined-v0`` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="snakeop.experiments.env:SnakeConfinedEnv")
