"""The learned controllers: GANO (the neural operator) and the recurrent-policy baseline.

Both run the same shared pipeline as every controller (`GaitController`): their
policy turns the causal proprioceptive field window into corrections (ΔA, Δφ, Δk)
per joint, which then go through the supervisor, Eq. 3, the impedance map and the
OSQP projection.

* `GANOController`: `FieldBuilder` → operator (Eq. 2) on the body grid → sampled at the
  joints. Ablations mask input channels at run time (values and their validity masks
  read "missing", the state the model was trained to degrade gracefully from with
  random pressure/inertial dropout): ``no_pressure``, ``no_current``, ``no_inertial``,
  ``angles_only`` (curvature and curvature rate only).
* `RecurrentController`: the same fields flattened into one global vector per tick
  through a GRU (no body structure), trained on the same data with the same budget.

Shipped checkpoints live in ``snakeop/assets/checkpoints/<name>/`` (safetensors +
JSON config + the calibration used in training); `snakeop train` regenerates them.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from snakeop.control.base import Observation, SceneInfo
from snakeop.control.gait_controller import GaitController
from snakeop.control.registry import register_controller
from snakeop.dynamics.spec import SpecError

__all__ = ["ABLATIONS", "GANOController", "RecurrentController", "asset_checkpoint", "student_policy"]

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "checkpoints"


def _ablation_channels() -> dict[str, tuple[int, ...]]:
    from snakeop.operator.fields import CHANNELS, VALUE_CHANNELS

    nv = len(VALUE_CHANNELS)

    def idx(*names):
        out = []
        for n in names:
            i = VALUE_CHANNELS.index(n)
            out += [i, i + nv]
        return tuple(out)

    keep_angles = idx("curvature", "curvature_rate")
    return {
        "none": (),
        "no_pressure": idx("pressure", "pressure_imbalance"),
        "no_current": idx("current"),
        "no_inertial": idx("accel"),
        "angles_only": tuple(i for i in range(len(CHANNELS)) if i not in keep_angles),
    }


ABLATIONS = ("none", "no_pressure", "no_current", "no_inertial", "angles_only")


def asset_checkpoint(name: str) -> Path:
    """Path of a shipped checkpoint (``gano_w48``, ``gano_w24``, ``gano_w64``, ``recurrent``)."""
    return ASSET_DIR / name


class _FieldPolicy(GaitController):
    """Shared part: calibration, field builder and runtime of a checkpoint."""

    kind = "operator"

    def __init__(self, checkpoint: str | Path | None = None, *, backend: str = "fast", ablation: str = "none",
                 **kw) -> None:
        super().__init__(**kw)
        if ablation not in ABLATIONS:
            raise SpecError(f"unknown ablation {ablation!r}: valid ablations are {', '.join(ABLATIONS)}")
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        self.backend = backend
        self.ablation = ablation
        self._runtime = None

    def _load(self, spec) -> None:
        from snakeop.operator.fields import Calibration, FieldBuilder
        from snakeop.operator.runtime import OperatorRuntime

        if self.checkpoint is None or not (self.checkpoint / "config.json").exists():
            raise SpecError(f"no checkpoint at {self.checkpoint}: run `snakeop train` or pass checkpoint=...")
        from snakeop.operator.checkpoint import load_checkpoint

        ckpt = load_checkpoint(self.checkpoint, spec=spec)
        if ckpt.kind != self.kind:
            raise SpecError(f"checkpoint {self.checkpoint} holds a {ckpt.kind!r} model, "
                            f"{type(self).__name__} needs {self.kind!r}")
        self._runtime = OperatorRuntime(ckpt, backend=self.backend)
        cal_path = self.checkpoint / "calibration.json"
        cal = Calibration.load(cal_path) if cal_path.exists() else Calibration.default(spec)
        cfg = self._runtime.config
        self._fields = FieldBuilder(spec, cal, n_s=cfg.n_s, window=cfg.window)
        self._drop = np.array(_ablation_channels()[self.ablation], dtype=np.intp)

    def reset_policy(self, info: SceneInfo, *, seed: int) -> None:
        if self._runtime is None:
            self._load(info.spec)
        self._fields.reset()
        self._runtime.reset()

    def policy(self, obs: Observation):
        t0 = time.perf_counter()
        self._fields.update(obs)
        col = self._fields.latest
        if self._drop.size:
            col = col.copy()
            col[self._drop] = 0.0
        t1 = time.perf_counter()
        u = self._runtime.step(col)
        uj = self._runtime.at_joints(u)
        t2 = time.perf_counter()
        self._timing["field"] = t1 - t0
        self._timing["inference"] = t2 - t1
        return uj[0], uj[1], uj[2]


class GANOController(_FieldPolicy):
    """The gait-adaptive neural operator behind the shared pipeline."""

    name = "gano"
    kind = "operator"


class RecurrentController(_FieldPolicy):
    """The recurrent-policy baseline (GRU over the flattened field) behind the shared pipeline."""

    name = "recurrent"
    kind = "recurrent"

    def __init__(self, checkpoint: str | Path | None = None, **kw) -> None:
        kw.setdefault("backend", "torch")
        super().__init__(checkpoint, **kw)


def student_policy(checkpoint: str | Path, spec):
    """A callable obs -> corrections for DAgger rollouts (the operator's policy alone)."""
    ctrl = GANOController(checkpoint)
    ctrl.spec = spec
    ctrl._timing = {"field": 0.0, "inference": 0.0, "projection": 0.0}
    ctrl._load(spec)
    ctrl._fields.reset()
    ctrl._runtime.reset()
    return ctrl.policy


def _gano(name: str, ckpt: str, ablation: str = "none"):
    def make(spec, checkpoint=None, **kw):
        c = GANOController(checkpoint or asset_checkpoint(ckpt), ablation=ablation, **kw)
        c.name = name
        return c

    return make


def _register() -> None:
    register_controller("gano", _gano("gano", "gano_w48"))
    for abl in ABLATIONS[1:]:
        register_controller(f"gano_{abl}", _gano(f"gano_{abl}", "gano_w48", abl))
    for w in (24, 64):
        if (asset_checkpoint(f"gano_w{w}") / "config.json").exists():
            register_controller(f"gano_w{w}", _gano(f"gano_w{w}", f"gano_w{w}"))
    register_controller("recurrent", lambda spec, checkpoint=None, **kw: RecurrentController(
        checkpoint or asset_checkpoint("recurrent"), **kw))


if (asset_checkpoint("gano_w48") / "config.json").exists():
    _register()
