"""The shipped nominal gait: the constant serpenoid and stiffness every controller corrects.

`shipped_nominal` reads ``snakeop/assets/nominal_gait.toml`` (a `NominalGait` gait
file), tuned on the training scene distribution by `snakeop.experiments.tuning.tune_nominal`
(``snakeop tune``); its procedure, budget, scores, scenes and provenance are in the
sidecar ``nominal_gait.json``. `GaitPipeline` uses it when no ``nominal=`` is given, so
the fixed baseline and every residual controller correct the same tuned gait; the
spec's open-space default stays available as `open_space_nominal` (the
``fixed_open_space`` reference row).
"""

from __future__ import annotations

import functools
from pathlib import Path

from snakeop.core.spec import SnakeSpec
from snakeop.serpenoid.gait_file import NominalGait, load_gait

__all__ = ["NOMINAL_GAIT_PATH", "NOMINAL_SIDECAR_PATH", "open_space_nominal", "shipped_nominal"]

NOMINAL_GAIT_PATH = Path(__file__).resolve().parents[1] / "assets" / "nominal_gait.toml"
NOMINAL_SIDECAR_PATH = NOMINAL_GAIT_PATH.with_suffix(".json")


@functools.lru_cache(maxsize=1)
def shipped_nominal() -> NominalGait:
    """The tuned nominal gait shipped with the package (read once)."""
    g = load_gait(NOMINAL_GAIT_PATH)
    if not isinstance(g, NominalGait):
        raise ValueError(f"gait file {NOMINAL_GAIT_PATH}: the shipped nominal must give stiffness_nm_per_rad")
    return g


def open_space_nominal(spec: SnakeSpec | None = None) -> NominalGait:
    """The spec's open-space default wave at the spec's nominal servo stiffness."""
    return NominalGait.from_spec(spec or SnakeSpec())
