"""Provenance stored beside every result: code version, package versions, content hashes."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

__all__ = ["PACKAGE_VERSION", "code_version", "package_versions", "sha256_text", "sha256_file", "short_hash",
           "write_json_atomic"]

PACKAGE_VERSION = "0.1.0"

#: The packages whose versions decide results bit for bit (MuJoCo above all).
RESULT_PACKAGES = ("mujoco", "numpy", "scipy", "torch", "casadi", "osqp", "pin", "gymnasium")


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``"0.1.0+g<commit>[.dirty]"`` from the checkout, or the bare version if not a checkout."""
    root = Path(__file__).resolve().parents[3]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return PACKAGE_VERSION
    if not sha:
        return PACKAGE_VERSION
    return f"{PACKAGE_VERSION}+g{sha}{'.dirty' if dirty else ''}"


@functools.lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    """Versions of Python and of `RESULT_PACKAGES` (``"absent"`` for one not installed)."""
    out = {"python": platform.python_version()}
    for name in RESULT_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def sha256_text(text: str | bytes) -> str:
    """Hex sha256 of a string (UTF-8) or bytes."""
    return hashlib.sha256(text.encode() if isinstance(text, str) else text).hexdigest()


def short_hash(text: str | bytes, n: int = 16) -> str:
    """The first ``n`` hex digits of `sha256_text`: content keys (MJCF, specs, designs)."""
    return sha256_text(text)[:n]


def sha256_file(path: str | Path, *, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (a temporary file in the same folder, then
    a rename): a reader never sees half a file, a killed writer leaves the old one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)
