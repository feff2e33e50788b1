"""Running a repository script as a user would: a fresh interpreter, only ``src`` on the path."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_script(script: str, *args: str) -> subprocess.CompletedProcess:
    """``python scripts/<script> ARGS`` with PYTHONPATH=src and an empty PATH (stdout, stderr captured)."""
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT / "src"), "PATH": ""}, timeout=300)
