"""Snapshots of an object's own state, for the rewinding state APIs (`Rig`, `GaitPipeline`)."""

from __future__ import annotations

import copy
from typing import Any, ClassVar

__all__ = ["Snapshot"]


class Snapshot:
    """``get_state``/``set_state`` by a deep copy of the object's own attributes.

    Attributes named in ``_SHARED`` (immutable settings: a spec, a frozen config) are left
    out of the snapshot. Works for frozen dataclasses too (restored with
    ``object.__setattr__``).
    """

    _SHARED: ClassVar[tuple[str, ...]] = ()

    def get_state(self) -> dict[str, Any]:
        return {k: copy.deepcopy(v) for k, v in vars(self).items() if k not in self._SHARED}

    def set_state(self, state: dict[str, Any]) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, copy.deepcopy(v))
