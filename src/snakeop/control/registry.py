"""Controllers by name: what campaigns, the CLI and the demo instantiate."""

from __future__ import annotations

from typing import Callable

from snakeop.control.base import Controller
from snakeop.dynamics.spec import SnakeSpec, SpecError

__all__ = ["CONTROLLERS", "make_controller", "register_controller"]

_FACTORIES: dict[str, Callable[..., Controller]] = {}


def register_controller(name: str, factory: Callable[..., Controller]) -> None:
    _FACTORIES[name] = factory


def _builtin() -> None:
    from snakeop.control.fixed import FixedSerpenoid
    from snakeop.control.impedance_baseline import ImpedanceAdaptive

    _FACTORIES.setdefault("fixed", lambda spec, **kw: FixedSerpenoid(**kw))
    _FACTORIES.setdefault("impedance", lambda spec, **kw: ImpedanceAdaptive(**kw))
    try:
        from snakeop.control import learned  # noqa: F401  (registers gano*, recurrent)
    except ImportError:
        pass
    try:
        from snakeop.mpc_baselines import mpc  # noqa: F401  (registers mpc_privileged, mpc_proprio)
    except ImportError:
        pass


def CONTROLLERS() -> list[str]:  # noqa: N802 - reads like a constant
    _builtin()
    return sorted(_FACTORIES)


def make_controller(name: str, spec: SnakeSpec | None = None, **kw) -> Controller:
    """Build a controller by name (see `CONTROLLERS()`)."""
    _builtin()
    if name not in _FACTORIES:
        raise SpecError(f"unknown controller {name!r}: valid controllers are {', '.join(sorted(_FACTORIES))}")
    return _FACTORIES[name](spec or SnakeSpec(), **kw)
