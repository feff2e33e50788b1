"""The learned controllers: GANO (the neural operator) and the recurrent-policy baseline.

Both are policies in the same `GaitPipeline` as every controller: each the causal proprioceptive field window into corrections (ΔA, Δφ, Δk)
per joint, which then go through the supervisor, Eq. 3, the impedance map and the
OSQP projection.

* `FieldPolicy` of kind ``operator`` (GANO): `FieldBuilder` → operator (Eq. 2) on the body grid → sampled at the
  joints. Ablations mask input channels at run time (values and their validity masks
  read "missing", the state the model was trained to degrade gracefully from with
  random pressure/inertial dropout): ``no_pressure``, ``no_current``, ``no_inertial``,
  ``angles_only`` (curvature and curvature rate only).
* `FieldPolicy` of kind ``recurrent``: the same fields flattened into one global vector per tick
  through a GRU (no body structure), trained on the same data with the same budget.

Shipped checkpoints live in ``snakeop/assets/checkpoints/<name>/`` (safetensors +
JSON config + the calibration used in training); `snakeop train` regenerates them.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import numpy as np

from snakeop.control.nominal import shipped_nominal
from snakeop.control.pipeline import GaitPipeline
from snakeop.control.steering import STEERING_SLIP_FACTOR, SteeringPolicy
from snakeop.core.bounds import CorrectionBounds
from snakeop.core.contract import Corrections, Observation, SceneInfo
from snakeop.core.errors import SpecError, check_range
from snakeop.core.spec import SnakeSpec
from snakeop.operator.checkpoint import load_checkpoint
from snakeop.operator.fields import CHANNELS, VALUE_CHANNELS, Calibration, FieldBuilder
from snakeop.operator.runtime import OperatorRuntime
from snakeop.serpenoid import EnvelopeKeeper, phase_from_lag

__all__ = ["ABLATIONS", "AMPLITUDE_COORDINATES", "PHASE_COORDINATES", "ablation_channels", "FieldPolicy", "asset_checkpoint",
           "resolve_checkpoint", "gano", "recurrent", "student_policy"]

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "checkpoints"

ABLATIONS = ("none", "no_pressure", "no_current", "no_inertial", "angles_only")

#: How a checkpoint's amplitude output reads (its ``extra.data.amplitude``; absent: joint):
#: ``joint``, Eq. 3's ΔA_i; ``envelope``, the amplitude correction at the nominal phase lag
#: whose wave keeps its lateral width when Δφ_i changes the lag: the joint amplitude is
#: A_i = (A + ΔW_i) sin²((φ + Δφ_i)/2) / sin²(φ/2) (`snakeop.serpenoid.envelope_keeping_amplitude`),
#: so ΔW = 0 lengthens or shortens the wave at the width the nominal fits into.
AMPLITUDE_COORDINATES = ("joint", "envelope")

#: How a checkpoint's phase output reads (its ``extra.data.phase``; absent: joint): ``joint``,
#: Eq. 3's Δφ_i (multiplied by the joint index in ψ_i = i (φ + Δφ_i)); ``lag``, the local
#: phase-lag field δφ_i, the lag between joint i−1 and joint i less the nominal's
#: (`snakeop.serpenoid.phase_from_lag`: Δφ_i = mean of δφ_1..δφ_i), clipped to the phase
#: bound before the read-out, so the read-out stays inside it.
PHASE_COORDINATES = ("joint", "lag")


def ablation_channels(ablation: str) -> tuple[int, ...]:
    """Field channels (values and their validity masks) an ablation removes."""
    if ablation not in ABLATIONS:
        raise SpecError(f"unknown ablation {ablation!r}: valid ablations are {', '.join(ABLATIONS)}")
    return _ablation_channels()[ablation]


def _ablation_channels() -> dict[str, tuple[int, ...]]:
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


def asset_checkpoint(name: str) -> Path:
    """Path of a shipped checkpoint (``gano_w48``, ``gano_w24``, ``gano_w64``, ``gano_w48_<ablation>``,
    ``recurrent``)."""
    return ASSET_DIR / name


def resolve_checkpoint(ref: str | Path) -> Path:
    """``ref`` as a checkpoint directory if it is one, else the shipped checkpoint of that name
    (which may not exist: loading it reports that)."""
    p = Path(ref)
    return p if (p / "config.json").exists() else asset_checkpoint(str(ref))


class FieldPolicy:
    """Calibration, field builder and runtime of a checkpoint: observation -> `Corrections`.

    Args:
        checkpoint: checkpoint directory.
        kind: the model kind the checkpoint must hold (``operator`` or ``recurrent``).
        spec: the robot (the checkpoint's spec hash must match).
        backend: runtime backend (``fast``, ``torch``, ``onnx``).
        ablation: input channels masked at run time (see `ABLATIONS`).
        name: report name.

    The checkpoint is loaded and checked at construction, so a bad or mismatched
    checkpoint fails before any simulation starts. ``bounds`` is the model's own output
    scaling; the pipeline must use the same bounds.
    """

    privileged = False

    def __init__(self, checkpoint: str | Path, *, kind: str, spec: SnakeSpec, backend: str = "fast",
                 ablation: str = "none", name: str = "gano", deadband_rad: float = 0.0) -> None:
        if ablation not in ABLATIONS:
            raise SpecError(f"unknown ablation {ablation!r}: valid ablations are {', '.join(ABLATIONS)}")
        self.checkpoint = Path(checkpoint)
        if not (self.checkpoint / "config.json").exists():
            raise SpecError(f"no checkpoint at {self.checkpoint}: run `snakeop train` or pass checkpoint=...")
        ckpt = load_checkpoint(self.checkpoint, spec=spec)
        if ckpt.kind != kind:
            raise SpecError(f"checkpoint {self.checkpoint} holds a {ckpt.kind!r} model, {name} needs {kind!r}")
        self.name = name
        self.kind = kind
        self.ablation = ablation
        self.spec = spec
        self.runtime = OperatorRuntime(ckpt, backend=backend)
        cfg = self.runtime.config
        self.bounds: CorrectionBounds = cfg.correction_bounds()
        self.steers = cfg.steers
        check_range("deadband_rad", deadband_rad, 0.0, self.bounds.head_offset_rad)
        if deadband_rad and not self.steers:
            raise SpecError(f"{name}: deadband_rad needs a steering checkpoint (steer=True); {self.checkpoint} has none")
        self.deadband_rad = float(deadband_rad)
        cal_path = self.checkpoint / "calibration.json"
        cal = Calibration.load(cal_path) if cal_path.exists() else Calibration.default(spec)
        self.fields = FieldBuilder(spec, cal, n_s=cfg.n_s, window=cfg.window)
        self._drop = np.array(_ablation_channels()[ablation], dtype=np.intp)
        self.last_field: np.ndarray | None = None
        data = ckpt.meta.get("extra", {}).get("data", {})
        self.amplitude = self._coordinates(data, "amplitude", AMPLITUDE_COORDINATES)
        self.phase = self._coordinates(data, "phase", PHASE_COORDINATES)
        self._a0 = self._phi0 = 0.0
        self._keep: EnvelopeKeeper | None = None  # set at reset around the nominal (envelope coordinates)

    def _coordinates(self, data: dict, channel: str, known: tuple[str, ...]) -> str:
        """The checkpoint's coordinates of one output channel (absent: joint), checked."""
        value = str(data.get(channel, "joint"))
        if value not in known:
            raise SpecError(f"checkpoint {self.checkpoint}: {channel} coordinates {value!r} are not one of "
                            f"{', '.join(known)}")
        return value

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        if info.spec.to_json() != self.spec.to_json():
            raise SpecError(f"{self.name}: the checkpoint was loaded for another spec than the scene's")
        self.fields.reset()
        self.runtime.reset()
        if self.amplitude == "envelope":
            nom = info.nominal if info.nominal is not None else shipped_nominal()
            self._a0, self._phi0 = float(nom.amplitude_rad), float(nom.phase_lag_rad)
            try:
                self._keep = EnvelopeKeeper(self._phi0)
            except ValueError:
                raise SpecError(f"{self.name}: envelope amplitude coordinates need a travelling nominal wave; "
                                f"phase_lag_rad={self._phi0:g} has none") from None

    def __call__(self, obs: Observation) -> Corrections:
        t0 = time.perf_counter()
        self.fields.update(obs)
        col = self.fields.latest
        if self._drop.size:
            col = col.copy()
            col[self._drop] = 0.0
        t1 = time.perf_counter()
        u = self.runtime.step(col)
        self.last_field = u  # the output field (K, n_s) of this call (the runtime's buffer: copy to keep)
        uj = self.runtime.at_joints(u)
        t2 = time.perf_counter()
        # a steering checkpoint's fourth channel: b(s) sampled at joint 0 is the head offset b_0
        b0 = float(uj[3, 0]) if self.steers else None
        if self.deadband_rad and b0 is not None:  # soft threshold: small bends are no bend
            b0 = math.copysign(max(abs(b0) - self.deadband_rad, 0.0), b0)
        bp = self.bounds.phase_rad
        if self.phase == "lag":  # Eq. 3's Δφ_i: the mean of the local lags up to joint i
            dphi = phase_from_lag(np.minimum(np.maximum(uj[1], -bp), bp))
        else:
            dphi = uj[1].copy()
        if self.amplitude == "envelope":  # the amplitude that keeps ΔW's width at the corrected lag
            lag = self._phi0 + np.minimum(np.maximum(dphi, -bp), bp)
            amp = self._keep(self._a0 + uj[0], lag) - self._a0
        else:
            amp = uj[0].copy()
        return Corrections(amp, dphi, uj[2].copy(), head_offset_rad=b0,
                           timing={"field": t1 - t0, "inference": t2 - t1})

    def get_state(self) -> dict:
        # the network weights are shared (immutable); the streaming buffers are copied
        rt = self.runtime
        memo = {id(rt.model): rt.model, id(rt.ckpt): rt.ckpt}
        return {"fields": copy.deepcopy(self.fields.__dict__), "runtime": copy.deepcopy(rt.__dict__, memo)}

    def set_state(self, state: dict) -> None:
        self.fields.__dict__.update(copy.deepcopy(state["fields"]))
        rt = self.runtime
        memo = {id(rt.model): rt.model, id(rt.ckpt): rt.ckpt}
        rt.__dict__.update(copy.deepcopy(state["runtime"], memo))


def student_policy(checkpoint: str | Path, spec: SnakeSpec) -> FieldPolicy:
    """The operator's policy alone (for DAgger rollouts inside the shared pipeline)."""
    return FieldPolicy(checkpoint, kind="operator", spec=spec, name="student")


def _gano_factory(name: str, ckpt: str, ablation: str = "none"):
    def make(spec: SnakeSpec, *, checkpoint: str | Path | None = None, backend: str = "fast",
             deadband_rad: float = 0.0, **kw) -> GaitPipeline:
        pol = FieldPolicy(checkpoint or asset_checkpoint(ckpt), kind="operator", spec=spec, backend=backend,
                          ablation=ablation, name=name, deadband_rad=deadband_rad)
        return GaitPipeline(pol, name=name, **kw)

    make.__doc__ = f"{name}: the operator from {ckpt} behind the shared pipeline (ablation {ablation!r})."
    return make


gano = _gano_factory("gano", "gano_w48")
gano_w24 = _gano_factory("gano_w24", "gano_w24")
gano_w64 = _gano_factory("gano_w64", "gano_w64")
# the operator after Eq. 4's closed-loop fine-tuning (RWR, `snakeop finetune`)
gano_rwr = _gano_factory("gano_rwr", "gano_w48_rwr")
# the operator trained for the labels' conditional median (L1 imitation) instead of their mean
gano_median = _gano_factory("gano_median", "gano_w48_median")
# after a fourth DAgger round concentrated on the regime boundary (κ 1.3-1.5)
gano_boundary = _gano_factory("gano_boundary", "gano_w48_boundary")
# ... and after a fifth, driven by gano_boundary
gano_boundary2 = _gano_factory("gano_boundary2", "gano_w48_boundary2")
# gano_boundary2's data and budget, with a two-regime head that commits (snakeop.operator.regimes)
gano_regimes = _gano_factory("gano_regimes", "gano_w48_regimes")
# gano_boundary2's five rounds plus the labels at scale (1 220 scenes of five kinds, noisy sensors)
gano_scale = _gano_factory("gano_scale", "gano_w48_scale")
# the same data and budget, the amplitude output in envelope coordinates (AMPLITUDE_COORDINATES)
gano_envelope = _gano_factory("gano_envelope", "gano_w48_envelope")
# gano_scale's data plus a sixth DAgger round at κ 1.3-1.5, gano_scale driving
gano_scale_dagger = _gano_factory("gano_scale_dagger", "gano_w48_scale_dagger")
# 200 scenes of the two-stage teacher's labels (the CasADi OCP proposes, the MuJoCo grid chooses)
gano_ocp = _gano_factory("gano_ocp", "gano_w48_ocp")
# gano_ocp's data, split, seed and budget with the clearance head (κ̂ read by the correction
# head, trained on the scene clearance of all 2 680 stored windows)
gano_ocp_kappa = _gano_factory("gano_ocp_kappa", "gano_w48_ocp_kappa")
# gano_ocp's corrections (distilled) with the curvature channel b(s): steering DAgger from
# gano_ocp with driver noise on the expert's round (DART), the scenes of gano_steer_dart
gano_ocp_steer = _gano_factory("gano_ocp_steer", "gano_w48_ocp_steer")
# gano_ocp_steer's run continued by two rounds rich in right turns and S-bends (κ 1.4-1.9);
# round 3's student, the first whose curvature channel reverses for an S-bend's second arc
gano_ocp_turns = _gano_factory("gano_ocp_turns", "gano_w48_ocp_turns")
# with the curvature channel b(s) (a fourth output), steering DAgger from gano_boundary
gano_steer = _gano_factory("gano_steer", "gano_w48_steer")
# the curvature channel alone over the nominal wave (ΔA/Δφ/Δk labelled 0), DAgger with
# driver noise on the expert's round (DART), κ 1.3-1.9 and S-bends in the scenes
gano_steer_dart = _gano_factory("gano_steer_dart", "gano_w48_steer_dart")
# gano_steer_dart refined on on-policy bend-teacher labels (g, ΔA, Δφ, Δk scored in MuJoCo)
gano_steer_bend = _gano_factory("gano_steer_bend", "gano_w48_steer_bend")
# the paper's ablations: networks retrained without the channel (and fed without it)
gano_no_pressure = _gano_factory("gano_no_pressure", "gano_w48_no_pressure", "no_pressure")
gano_no_current = _gano_factory("gano_no_current", "gano_w48_no_current", "no_current")
gano_no_inertial = _gano_factory("gano_no_inertial", "gano_w48_no_inertial", "no_inertial")
gano_angles_only = _gano_factory("gano_angles_only", "gano_w48_angles_only", "angles_only")
# robustness rows: the full network with the channel masked at run time
gano_masked_no_pressure = _gano_factory("gano_masked_no_pressure", "gano_w48", "no_pressure")
gano_masked_no_current = _gano_factory("gano_masked_no_current", "gano_w48", "no_current")
gano_masked_no_inertial = _gano_factory("gano_masked_no_inertial", "gano_w48", "no_inertial")
gano_masked_angles_only = _gano_factory("gano_masked_angles_only", "gano_w48", "angles_only")


class WithSteeringRule:
    """A learned policy's ΔA/Δφ/Δk with the steering baseline's rule setting b_0 (an ablation:
    the same corrections, the curvature channel by the stated rule instead of learned)."""

    privileged = False

    def __init__(self, learned: FieldPolicy, rule, name: str) -> None:
        self.learned, self.rule, self.name = learned, rule, name

    def reset(self, info: SceneInfo, *, seed: int = 0) -> None:
        self.learned.reset(info, seed=seed)
        self.rule.reset(info, seed=seed)

    def __call__(self, obs: Observation) -> Corrections:
        c = self.learned(obs)
        c.head_offset_rad = self.rule(obs).head_offset_rad
        return c

    def get_state(self) -> dict:
        return {"learned": self.learned.get_state(), "rule": self.rule.get_state()}

    def set_state(self, state: dict) -> None:
        self.learned.set_state(state["learned"])
        self.rule.set_state(state["rule"])


def gano_rule_steering(spec: SnakeSpec, *, checkpoint: str | Path | None = None, backend: str = "fast",
                       **kw) -> GaitPipeline:
    """gano_boundary's corrections with the steering baseline's b_0 rule (its tuned gains and slip factor)."""
    name = "gano_rule_steering"
    pol = FieldPolicy(checkpoint or asset_checkpoint("gano_w48_boundary"), kind="operator", spec=spec,
                      backend=backend, name=name)
    kw = {"slip_factor": STEERING_SLIP_FACTOR} | kw
    return GaitPipeline(WithSteeringRule(pol, SteeringPolicy(), name), name=name, **kw)


def recurrent(spec: SnakeSpec, *, checkpoint: str | Path | None = None, backend: str = "torch",
              **kw) -> GaitPipeline:
    """The recurrent-policy baseline behind the shared pipeline."""
    pol = FieldPolicy(checkpoint or asset_checkpoint("recurrent"), kind="recurrent", spec=spec, backend=backend,
                      name="recurrent")
    return GaitPipeline(pol, name="recurrent", **kw)


def _recurrent_factory(name: str, ckpt: str, data: str):
    def make(spec: SnakeSpec, *, checkpoint: str | Path | None = None, backend: str = "torch",
             **kw) -> GaitPipeline:
        pol = FieldPolicy(checkpoint or asset_checkpoint(ckpt), kind="recurrent", spec=spec, backend=backend,
                          name=name)
        return GaitPipeline(pol, name=name, **kw)

    make.__doc__ = f"{name}: the recurrent baseline from {ckpt}, trained on the same data as {data}."
    return make


recurrent_boundary = _recurrent_factory("recurrent_boundary", "recurrent_boundary", "gano_boundary")
recurrent_boundary2 = _recurrent_factory("recurrent_boundary2", "recurrent_boundary2", "gano_boundary2")
recurrent_regimes = _recurrent_factory("recurrent_regimes", "recurrent_regimes", "gano_regimes")
recurrent_scale = _recurrent_factory("recurrent_scale", "recurrent_scale", "gano_scale")
recurrent_envelope = _recurrent_factory("recurrent_envelope", "recurrent_envelope", "gano_envelope")
recurrent_scale_dagger = _recurrent_factory("recurrent_scale_dagger", "recurrent_scale_dagger", "gano_scale_dagger")
recurrent_ocp = _recurrent_factory("recurrent_ocp", "recurrent_ocp", "gano_ocp")
recurrent_ocp_steer = _recurrent_factory("recurrent_ocp_steer", "recurrent_ocp_steer", "gano_ocp_steer")
recurrent_ocp_turns = _recurrent_factory("recurrent_ocp_turns", "recurrent_ocp_turns", "gano_ocp_turns")
recurrent_steer = _recurrent_factory("recurrent_steer", "recurrent_steer", "gano_steer")
recurrent_steer_dart = _recurrent_factory("recurrent_steer_dart", "recurrent_steer_dart", "gano_steer_dart")
recurrent_steer_bend = _recurrent_factory("recurrent_steer_bend", "recurrent_steer_bend", "gano_steer_bend")
