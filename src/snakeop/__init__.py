"""snakeop: proprioceptive gait adaptation of snake robots in confined spaces.

Layers (imports point one way, bottom to top; enforced by import-linter, see
``docs/architecture.md``):

* `snakeop.core` — `SnakeSpec`, the plant↔controller contract, `CorrectionBounds`,
  the user-error type, validated configs, provenance;
* `snakeop.serpenoid` — the gait (Eq. 1, Eq. 3), saturation, phase continuity, offsets;
* `snakeop.dynamics` — MuJoCo scenes and rig, sensors, disturbances, Pinocchio /
  CasADi models, contact models;
* `snakeop.control` — the one gait pipeline, the OSQP projection, the supervisor, the
  baselines' policies, the referee, the 80 Hz loop, the controller registry;
* `snakeop.operator` — proprioceptive fields, the neural operator, training, runtime,
  the learned policies;
* `snakeop.mpc_baselines` — the CasADi teacher and the MPC policies;
* `snakeop.analysis` — metrics, results store, statistics, report, stability, saturation;
* `snakeop.experiments` — tuning, target generation, campaigns, the limit search, the
  Gymnasium environment, benchmarks;
* `snakeop.cli` — the ``snakeop`` command.
"""

from snakeop.core.provenance import PACKAGE_VERSION, code_version

__version__ = PACKAGE_VERSION
__all__ = ["__version__", "code_version", "ENV_ID"]

ENV_ID = "snakeop/SnakeConfined-v0"


def _register_env() -> None:
    # Registration names the entry point by string: the environment module (and the
    # whole stack under it) loads only when an environment is made.
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium missing: the rest of the package still works
        return
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="snakeop.experiments.env:SnakeConfinedEnv")


_register_env()
