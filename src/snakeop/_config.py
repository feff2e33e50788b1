"""The one rule every config dataclass's ``from_dict`` shares: unknown keys are errors."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Mapping

__all__ = ["known_kwargs"]


def known_kwargs(cls: type, data: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` after checking every key names a field of the dataclass ``cls``.

    Raises:
        ValueError: naming the unknown key(s), the class and its valid keys.
    """
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown key(s) in {cls.__name__}: {', '.join(unknown)} (valid: {', '.join(sorted(names))})")
    return dict(data)
