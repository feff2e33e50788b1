"""Running a repository script as a user would: a fresh interpreter, only ``src`` on the path."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_script(script: str, *args: str) -> subprocess.CompletedProcess:
    """``python scripts/<script> ARGS`` with PYTHONPATH=src and an empty PATH (stdout, stderr captured)."""
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""}, timeout=300)


def load_script(script: str):
    """``scripts/<script>`` imported as a module (its ``main`` not run), to test its functions."""
    spec = importlib.util.spec_from_file_location(Path(script).stem, ROOT / "scripts" / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
