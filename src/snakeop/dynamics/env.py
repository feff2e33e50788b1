"""Gymnasium environment ``snakeop/SnakeConfined-v0``: the rig behind the standard RL API.

Observations are the proprioceptive sensor streams (a `Dict` space: encoders, motor
currents, link accelerometers flattened, pressure strips); ground truth goes to
``info`` only. Actions, by ``action_mode``:

* ``"gait"`` (default): normalised corrections in [-1, 1] of the spec's serpenoid gait,
  (ΔA, Δφ, Δk) per joint, scaled by ``gait_bounds`` and applied through Eq. 3 with a
  phase accumulator (`snakeop.serpenoid.CorrectedGait`), so the command is continuous;
* ``"joint"``: joint targets as a fraction of the joint limit, and stiffness as a
  position in [-1, 1] of the log stiffness range.

Reward: centreline progress of the head per step (m) minus ``energy_weight`` times
the electrical energy of the step (J). Episodes terminate on success or a jam and are
truncated at the time limit. Seeded and deterministic: the same seed gives the same
episode bit for bit.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from snakeop.control.base import Command
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene
from snakeop.dynamics.spec import SnakeSpec, SpecError

__all__ = ["SnakeConfinedEnv", "ENV_ID", "register"]

ENV_ID = "snakeop/SnakeConfined-v0"


class SnakeConfinedEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, *, scene: SceneParams | dict | None = None, spec: SnakeSpec | None = None,
                 action_mode: str = "gait", time_limit_s: float = 60.0, jam_window_s: float = 10.0,
                 jam_eps_m: float = 0.02, energy_weight: float = 1e-4, disturbances=(),
                 gait_bounds: tuple[float, float, float] = (0.3, 1.2, 1.0), render_mode: str | None = None) -> None:
        if action_mode not in ("gait", "joint"):
            raise SpecError(f"action_mode={action_mode!r} must be 'gait' or 'joint'")
        if render_mode not in (None, "rgb_array"):
            raise SpecError(f"render_mode={render_mode!r} must be None or 'rgb_array'")
        self.spec_ = spec or SnakeSpec()
        params = scene if isinstance(scene, SceneParams) else SceneParams(**(scene or {}))
        self.scene = build_scene(params, self.spec_)
        self.rig = Rig(self.scene, disturbances=disturbances)
        self.action_mode = action_mode
        self.time_limit_s = time_limit_s
        self.jam_ticks = int(round(jam_window_s * self.spec_.control_hz))
        self.jam_eps_m = jam_eps_m
        self.energy_weight = energy_weight
        self.gait_bounds = gait_bounds
        self.render_mode = render_mode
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
        self._gait = None

    # ---- helpers --------------------------------------------------------------------
    def _obs(self, o) -> dict[str, np.ndarray]:
        return {"q": o.q.astype(np.float64), "qd": o.qd.astype(np.float64), "current": o.current.astype(np.float64),
                "accel": o.accel.reshape(-1).astype(np.float64), "pressure": o.pressure.astype(np.float64),
                "module_ok": o.module_ok.astype(np.int8)}

    def _command(self, action: np.ndarray) -> Command:
        sp, act = self.spec_, self.spec_.actuator
        a = np.clip(np.nan_to_num(np.asarray(action, dtype=float), nan=0.0), -1.0, 1.0)
        nj = sp.n_joints
        lo, hi = act.stiffness_range_nm_per_rad
        if self.action_mode == "joint":
            q = a[:nj] * sp.joint_limit_rad
            k = np.exp(math.log(lo) + 0.5 * (a[nj:] + 1.0) * (math.log(hi) - math.log(lo)))
        else:
            da, dp, dk = (a[i * nj:(i + 1) * nj] * b for i, b in enumerate(self.gait_bounds))
            q = self._gait.step(sp.control_period_s, da, dp)
            k = act.stiffness_nm_per_rad * np.exp(dk * math.log(hi / act.stiffness_nm_per_rad))
        c = np.full(nj, act.damping_nms_per_rad)
        return Command(q_target=q, stiffness=np.clip(k, lo, hi), damping=c)

    # ---- gym API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        s = int(self.np_random.integers(0, 2**31 - 1)) if seed is None else int(seed)
        obs = self.rig.reset(seed=s)
        if self.action_mode == "gait":
            from snakeop.serpenoid import CorrectedGait, SerpenoidParams

            self._gait = CorrectedGait(self.spec_, SerpenoidParams.from_spec(self.spec_))
            self._gait.reset()
        self._hist = [0.0]
        self._energy = 0.0
        return self._obs(obs), {"head_s": 0.0}

    def step(self, action):
        cmd = self._command(action)
        e0 = self.rig.energy_j
        s0 = self._hist[-1]
        self.rig.apply(cmd)
        obs = self.rig.observe()
        tr = self.rig.truth()
        s = float(tr["head_s"])
        self._hist.append(s)
        reward = (s - s0) - self.energy_weight * (self.rig.energy_j - e0)
        success = s >= self.rig.exit_distance_m
        jam = len(self._hist) > self.jam_ticks and s - self._hist[-1 - self.jam_ticks] < self.jam_eps_m
        truncated = self.rig.t >= self.time_limit_s - 1e-9 and not (success or jam)
        info = {"head_s": s, "success": success, "jam": jam, "head_lat": tr["head_lat"],
                "wall_force": tr["wall_force"], "slip_speed": tr["slip_speed"]}
        return self._obs(obs), float(reward), bool(success or jam), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from snakeop.dynamics.render import draw_scene

        fig, ax = plt.subplots(figsize=(6, 3))
        draw_scene(ax, self.scene, self.rig.link_poses())
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return img


def register() -> None:
    """Register ``snakeop/SnakeConfined-v0`` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="snakeop.dynamics.env:SnakeConfinedEnv")
