"""The controller registry: an explicit table; unknown or broken entries fail loudly."""

import pytest

from snakeop.control import registry as R
from snakeop.core.errors import SpecError


def test_unknown_controller_names_the_valid_ones():
    with pytest.raises(SpecError, match="valid controllers are .*fixed"):
        R.make_controller("no_such_controller")


def test_a_broken_entry_fails_loudly_not_silently(monkeypatch):
    table = dict(R.REGISTRY)
    table["ghost"] = R.ControllerEntry("ghost", "snakeop.control.no_such_module:factory", False, "broken on purpose")
    table["typo"] = R.ControllerEntry("typo", "snakeop.control.fixed:no_such_factory", False, "broken on purpose")
    monkeypatch.setattr(R, "REGISTRY", table)
    for name in ("ghost", "typo"):
        with pytest.raises(RuntimeError, match=f"controller '{name}': registry entry .* is broken"):
            R.make_controller(name)


def test_a_controller_contradicting_its_declared_privilege_is_refused(monkeypatch):
    table = dict(R.REGISTRY)
    table["liar"] = R.ControllerEntry("liar", "snakeop.control.fixed:fixed_serpenoid", True, "declares privileged")
    monkeypatch.setattr(R, "REGISTRY", table)
    with pytest.raises(RuntimeError, match="declares privileged=False but the registry says True"):
        R.make_controller("liar")


def test_every_entry_builds_and_agrees_with_its_declaration():
    cheap = {"population": 4, "iterations": 1, "horizon_s": 0.5}
    for name, entry in R.REGISTRY.items():
        ctrl = R.make_controller(name, **(cheap if name.startswith("mpc_") else {}))
        assert ctrl.name == name and bool(ctrl.privileged) is entry.privileged
