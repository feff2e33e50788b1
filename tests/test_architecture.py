"""Architecture rules checked on the source tree itself.

(a) the import-linter layer contracts in pyproject.toml hold;
(b) no function body imports `snakeop` unless that line says why (an optional heavy
    dependency such as onnx);
(c) nothing shipped (src/, docs/, README.md, the asset JSON) names a build machine's
    absolute path.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "snakeop"

_ELSEWHERE: tuple[str, ...] = ()
_NOTES: tuple[str, ...] = ()

_MACHINE_PATH = re.compile(r"(?<![\w.~-])/(?:work|tmp|root|home)/")


def _function_body_snakeop_imports(path: Path) -> list[tuple[int, str]]:
    """(line, text) of each `import snakeop...` / `from snakeop... import` inside a function."""
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    out = []
    for fn in ast.walk(ast.parse(text, filename=str(path))):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.Import):
                hit = any(a.name == "snakeop" or a.name.startswith("snakeop.") for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                hit = node.level == 0 and (node.module == "snakeop" or (node.module or "").startswith("snakeop."))
            else:
                continue
            if hit:
                out.append((node.lineno, lines[node.lineno - 1]))
    return sorted(set(out))


def test_scanner_finds_function_body_imports(tmp_path):
    """The AST scan itself, on a file with one of each case."""
    f = tmp_path / "m.py"
    f.write_text(
        "import snakeop.core\n"                          # module level: fine
        "def a():\n"
        "    from snakeop.core import spec\n"            # line 3: body import
        "def b():\n"
        "    import snakeop.dynamics.rig as r  # why\n"  # line 5: body import with a comment
        "    from . import x\n"                          # relative: not a snakeop absolute import
        "    import snakeopx\n"                          # a different package
        "class C:\n"
        "    def m(self):\n"
        "        from snakeop import operator\n"         # line 10: method body
    )
    assert [n for n, _ in _function_body_snakeop_imports(f)] == [3, 5, 10]


def test_no_uncommented_function_body_snakeop_imports():
    bad = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        if rel.startswith(_ELSEWHERE):
            continue
        for lineno, line in _function_body_snakeop_imports(path):
            if "#" not in line:
                bad.append(f"src/snakeop/{rel}:{lineno}: {line.strip()}")
    assert not bad, "function-body snakeop imports without a comment saying why:\n" + "\n".join(bad)


def _shipped_files() -> list[Path]:
    files = [p for p in (ROOT / "src").rglob("*") if p.is_file() and p.suffix in (".py", ".md", ".json", ".toml",
                                                                                    ".txt", ".xml", ".cfg")]
    files += [p for p in (ROOT / "docs").rglob("*") if p.is_file()]
    files += [ROOT / "README.md"]
    return [p for p in files if p.relative_to(ROOT).as_posix() not in _NOTES and "__pycache__" not in p.parts]


def test_machine_path_pattern():
    assert _MACHINE_PATH.search('"checkpoint": "/work/data/train_r1/operator"')
    assert _MACHINE_PATH.search("cd /tmp/x && run") and _MACHINE_PATH.search("~ is /home/me/")
    assert not _MACHINE_PATH.search("see docs/work/notes and ./tmp/out and a/home/b")


def test_no_build_machine_paths_shipped():
    bad = []
    for path in _shipped_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            if _MACHINE_PATH.search(line):
                bad.append(f"{path.relative_to(ROOT).as_posix()}:{lineno}: {line.strip()[:120]}")
    assert not bad, "absolute build-machine paths in shipped files:\n" + "\n".join(bad)


def test_import_layers_contracts_hold():
    exe = Path(sys.executable).parent / ("lint-imports.exe" if os.name == "nt" else "lint-imports")
    if not exe.exists():
        pytest.skip("lint-imports (import-linter) is not installed beside this interpreter")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    res = subprocess.run([str(exe)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "0 broken" in res.stdout
