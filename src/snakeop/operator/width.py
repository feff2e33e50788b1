"""Learned controllers that bound the wave's width: the clearance estimate in the pipeline.

A wave wider than the passage backs up (docs/results.md §16–§17). These policies wrap a
correction policy and set ``Corrections.envelope_width_m``, which the shared pipeline turns
into a per-joint amplitude cap (`snakeop.serpenoid.WidthFit`):

* `WithClearanceEstimate`: the width from the learned clearance estimator
  (`snakeop.operator.clearance`), reading the same observation through its own field
  builder. Proprioceptive only, so not privileged.
* `WithTrueWidth`: the scene's narrowest width, plus a margin. A privileged reference (it
  sees the geometry): the ceiling of what a perfect estimate buys.

The registry rows built here (`gano_width`, `recurrent_width`, `gano_steer_width`,
`recurrent_steer_width`, `gano_width_oracle`, `recurrent_width_oracle`) wrap the shipped
correction checkpoints unchanged, so each is compared with its unwrapped twin on the same
scenes and seeds, and GANO and the GRU share one estimator.
"""

from __future__ import annotations

import copy
from pathlib import Path

from snakeop.control.nominal import shipped_nominal
from snakeop.control.pipeline import GaitPipeline
from snakeop.core.contract import Corrections, Observation, SceneInfo
from snakeop.core.errors import SpecError, check_range
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import CheckpointError, load_checkpoint
from snakeop.operator.clearance import ClearanceEstimator
from snakeop.operator.fields import Calibration, FieldBuilder
from snakeop.operator.policies import FieldPolicy, asset_checkpoint
from snakeop.serpenoid import envelope_width

__all__ = ["CLEARANCE_CHECKPOINT", "load_clearance_estimator", "WithClearanceEstimate", "WithTrueWidth",
           "gano_width", "recurrent_width", "gano_steer_width", "recurrent_steer_width", "gano_ocp_kappa_width",
           "gano_ocp_turns_kappa_width", "gano_width_oracle",
           "recurrent_width_oracle"]

#: the shipped clearance estimator (`snakeop clearance` regenerates it)
CLEARANCE_CHECKPOINT = "clearance"


def load_clearance_estimator(path: str | Path, spec: SnakeSpec) -> ClearanceEstimator:
    """The numpy runtime of a clearance checkpoint (checked: kind, spec, channels, weights)."""
    path = Path(path)
    if not (path / "config.json").exists():
        raise SpecError(f"no clearance checkpoint at {path}: run `snakeop clearance` or pass clearance=...")
    ckpt = load_checkpoint(path, spec=spec)
    if ckpt.kind != "clearance":
        raise CheckpointError(f"checkpoint {path} holds a {ckpt.kind!r} model, a clearance estimator is needed")
    return ClearanceEstimator(ckpt.model, diameter_m=spec.diameter_m)


class _Wrapped:
    """Delegation of reset and the state API to the wrapped correction policy."""

    privileged = False

    def __init__(self, inner, name: str) -> None:
        self.inner, self.name = inner, name
        self.bounds = getattr(inner, "bounds", None)
        self.steers = bool(getattr(inner, "steers", False))

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.inner.reset(info, seed=seed)


class WithClearanceEstimate(_Wrapped):
    """The wrapped policy's corrections with the clearance estimator's width as their width bound.

    Args:
        inner: the correction policy (e.g. a `FieldPolicy`).
        estimator: the clearance estimator's runtime.
        spec: the robot (its field builder uses the default calibration, as in training).
        name: report name.
        margin_m: subtracted from the estimate (m, >= 0).
        floor: ``"nominal"`` (default): the bound is never below the nominal wave's own
            envelope (`envelope_width` of the nominal the pipeline runs), so the estimate
            limits how much a correction widens the wave but never narrows the tuned
            nominal; ``"none"``: the estimate alone.

    Why the floor: a passage wider than the body's reach leaves no trace in the fields, so
    a conservative estimate there says "as narrow as the wave I see", and a bound at that
    width holds the wave where it is; from the ramp-in's small wave it ratchets it down to
    a standstill (`docs/results.md` §17).

    Until the estimator's warm-up has passed, no bound is set.
    """

    FLOORS = ("nominal", "none")

    def __init__(self, inner, estimator: ClearanceEstimator, spec: SnakeSpec, *, name: str,
                 margin_m: float = 0.0, floor: str = "nominal") -> None:
        super().__init__(inner, name)
        self.estimator = estimator
        self.margin_m = check_range("margin_m", margin_m, 0.0, 0.1)
        if floor not in self.FLOORS:
            raise SpecError(f"floor={floor!r}: valid floors are {', '.join(self.FLOORS)}")
        self.floor = floor
        self._floor_m = 0.0
        cfg = estimator.config
        self.fields = FieldBuilder(spec, Calibration.default(spec), n_s=cfg.n_s, window=1)
        self.last_width_m: float | None = None

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        super().reset(info, seed=seed)
        self.fields.reset()
        self.estimator.reset()
        self.last_width_m = None
        if self.floor == "nominal":
            nom = info.nominal if info.nominal is not None else shipped_nominal()
            self._floor_m = float(envelope_width(nom, info.spec))

    def __call__(self, obs: Observation) -> Corrections:
        c = self.inner(obs)
        self.fields.update(obs)
        w = self.estimator.update(self.fields.latest)
        self.last_width_m = None if w is None else max(w - self.margin_m, self._floor_m)
        c.envelope_width_m = self.last_width_m
        return c

    def get_state(self) -> dict:
        return {"inner": self.inner.get_state(), "estimator": self.estimator.get_state(),
                "fields": copy.deepcopy(self.fields.__dict__),
                "last_width_m": self.last_width_m}

    def set_state(self, state: dict) -> None:
        self.inner.set_state(state["inner"])
        self.estimator.set_state(state["estimator"])
        self.fields.__dict__.update(copy.deepcopy(state["fields"]))
        self.last_width_m = state["last_width_m"]


class WithTrueWidth(_Wrapped):
    """The wrapped policy's corrections bounded by the scene's narrowest width (privileged reference).

    Args:
        inner: the correction policy.
        name: report name.
        margin_m: subtracted from the true width (m, may be negative to overstate it).
        bound: ``"envelope"``, the pipeline's amplitude cap (``Corrections.envelope_width_m``),
            or ``"rows"``, the projection's clearance rows (``width_estimate_m``) instead.
    """

    privileged = True
    BOUNDS = ("envelope", "rows")

    def __init__(self, inner, *, name: str, margin_m: float = 0.0, bound: str = "envelope") -> None:
        super().__init__(inner, name)
        self.margin_m = check_range("margin_m", margin_m, -0.1, 0.1)
        if bound not in self.BOUNDS:
            raise SpecError(f"bound={bound!r}: valid bounds are {', '.join(self.BOUNDS)}")
        self.bound = bound
        self.width_m: float | None = None

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        if info.privileged is None:
            raise SpecError(f"{self.name} is a privileged reference: it needs the scene (run it through "
                            f"run_traversal, which hands a privileged controller the scene)")
        super().reset(info, seed=seed)
        self.width_m = float(info.privileged.width_m) - self.margin_m

    def __call__(self, obs: Observation) -> Corrections:
        c = self.inner(obs)
        if self.bound == "envelope":
            c.envelope_width_m = self.width_m
        else:
            c.width_estimate_m = self.width_m
        return c

    def get_state(self) -> dict:
        return {"inner": self.inner.get_state(), "width_m": self.width_m}

    def set_state(self, state: dict) -> None:
        self.inner.set_state(state["inner"])
        self.width_m = state["width_m"]


def _width_factory(name: str, ckpt: str, kind: str, *, oracle: bool = False):
    default_backend = "fast" if kind == "operator" else "torch"

    def make(spec: SnakeSpec, *, checkpoint: str | Path | None = None, clearance: str | Path | None = None,
             backend: str = default_backend, margin_m: float = 0.0, bound: str = "envelope",
             floor: str = "nominal", **kw) -> GaitPipeline:
        pol = FieldPolicy(checkpoint or asset_checkpoint(ckpt), kind=kind, spec=spec, backend=backend, name=name)
        if oracle:
            wrapped = WithTrueWidth(pol, name=name, margin_m=margin_m, bound=bound)
        else:
            if bound != "envelope":
                raise SpecError(f"{name}: bound={bound!r} is for the privileged references; the estimate bounds "
                                f"the envelope")
            est = load_clearance_estimator(clearance or asset_checkpoint(CLEARANCE_CHECKPOINT), spec)
            wrapped = WithClearanceEstimate(pol, est, spec, name=name, margin_m=margin_m, floor=floor)
        return GaitPipeline(wrapped, name=name, **kw)

    src = "the scene's true narrowest width (privileged)" if oracle else "the shipped clearance estimator"
    make.__doc__ = f"{name}: the {kind} from {ckpt}, its wave's width bounded by {src}."
    return make


gano_width = _width_factory("gano_width", "gano_w48_scale", "operator")
recurrent_width = _width_factory("recurrent_width", "recurrent_scale", "recurrent")
gano_steer_width = _width_factory("gano_steer_width", "gano_w48_steer_dart", "operator")
recurrent_steer_width = _width_factory("recurrent_steer_width", "recurrent_steer_dart", "recurrent")
gano_ocp_steer_width = _width_factory("gano_ocp_steer_width", "gano_w48_ocp_steer", "operator")
gano_ocp_kappa_width = _width_factory("gano_ocp_kappa_width", "gano_w48_ocp_kappa", "operator")
gano_ocp_turns_kappa_width = _width_factory("gano_ocp_turns_kappa_width", "gano_w48_ocp_turns_kappa", "operator")
recurrent_ocp_steer_width = _width_factory("recurrent_ocp_steer_width", "recurrent_ocp_steer", "recurrent")
gano_width_oracle = _width_factory("gano_width_oracle", "gano_w48_scale", "operator", oracle=True)
recurrent_width_oracle = _width_factory("recurrent_width_oracle", "recurrent_scale", "recurrent", oracle=True)
