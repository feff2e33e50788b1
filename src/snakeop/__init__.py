"""snakeop: proprioceptive gait adaptation of snake robots in confined spaces.

Subpackages (imports point one way, top to bottom):

* `snakeop.serpenoid` — the gait (Eq. 1, Eq. 3), saturation, phase continuity, offsets;
* `snakeop.dynamics` — `SnakeSpec`, MuJoCo scenes and rig, sensors, disturbances,
  Pinocchio / CasADi models, the Gymnasium environment;
* `snakeop.operator` — proprioceptive fields, the neural operator, training, runtime;
* `snakeop.mpc_baselines` — OSQP projection, the CasADi teacher, MPC baselines;
* `snakeop.control` — the controllers behind one interface, the supervisor, the loop;
* `snakeop.analysis` — metrics, campaigns, results store, statistics, report.
"""

from snakeop._version import code_version

__version__ = "0.1.0"
__all__ = ["__version__", "code_version"]


def _register_env() -> None:
    try:
        from snakeop.dynamics.env import register
    except ImportError:  # gymnasium missing: the rest of the package still works
        return
    register()


_register_env()
