"""Validated configuration: the one ``from_dict``/``to_dict`` rule every config class shares.

Unknown keys are errors (a typo must not silently fall back to a default), values are
range-checked in each class's ``__post_init__`` with `snakeop.core.errors` helpers.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import Any, Mapping

from snakeop.core.errors import SpecError

__all__ = ["known_kwargs", "ConfigMixin", "read_toml"]


def known_kwargs(cls: type, data: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` after checking every key names a field of the dataclass ``cls``.

    Raises:
        SpecError: ``data`` is not a mapping, or names unknown key(s) (listed with the valid ones).
    """
    if not isinstance(data, Mapping):
        raise SpecError(f"{cls.__name__} expects a mapping of settings, got {type(data).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise SpecError(f"unknown key(s) in {cls.__name__}: {', '.join(unknown)} (valid: {', '.join(sorted(names))})")
    return dict(data)


class ConfigMixin:
    """``from_dict`` (strict) and ``to_dict`` for a dataclass config."""

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        return cls(**known_kwargs(cls, data))

    def to_dict(self) -> dict[str, Any]:
        assert is_dataclass(self)
        return asdict(self)


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The table of a TOML file, or a `SpecError` naming ``what`` (e.g. ``"gait file"``) and the path."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise SpecError(f"{what} {path} is a directory") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{what} {path} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{what} {path} is not valid TOML: {exc}") from None
