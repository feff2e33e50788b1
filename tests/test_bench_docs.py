"""Kept benchmark results: the save helper, every script's ``--save``, and docs/results.md citations.

Citation convention (docs/results.md): a table with the columns ``measured``, ``key``,
``load`` and ``source``. ``source`` names a kept file ``docs/bench/<name>.json``;
``key`` lists, comma-separated, the JSON path of each number in ``measured`` (path
parts joined by ``/``, list items by index); ``load`` is the 1-minute load average the
run started under (``machine/loadavg_at_start/0``). A quoted number must equal the
stored one rounded to the quoted number of decimals.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import snakeop.experiments.bench as bench
from snakeop.cli import main
from snakeop.experiments.bench import MACHINE_KEYS, emit, machine_info

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"
NUM = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?(?:e-?\d+)?")


def _get(obj, path: str):
    for part in path.split("/"):
        obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


def _matches(quoted: str, value) -> bool:
    """``value`` rounded as ``quoted`` is written (decimals of the mantissa in e-notation)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    mant, _, exp = quoted.partition("e")
    scale = 10.0 ** int(exp) if exp else 1.0
    dec = len(mant.split(".")[1]) if "." in mant else 0
    return round(float(value) / scale, dec) == pytest.approx(float(mant), abs=1e-12)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def cited_rows(text: str) -> list[dict[str, str]]:
    """Rows of every markdown table whose header has measured/key/load/source columns."""
    rows, header = [], None
    for line in text.splitlines():
        if not line.lstrip().startswith("|"):
            header = None
            continue
        cells = _cells(line)
        if header is None:
            header = [c.lower() for c in cells]
            continue
        if set(cells) <= {"", "---"} or all(set(c) <= set("-: ") for c in cells):
            continue
        if {"measured", "key", "load", "source"} <= set(header) and len(cells) == len(header):
            rows.append(dict(zip(header, cells)))
    return rows


def test_emit_prints_and_keeps_one_object_with_the_machine(tmp_path, capsys):
    machine = machine_info()
    assert set(MACHINE_KEYS) <= set(machine)
    assert len(machine["loadavg_at_start"]) == 3 and all(x >= 0 for x in machine["loadavg_at_start"])
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown", machine["git_commit"])
    assert machine["versions"]["numpy"] and machine["cpu_count"] >= 1
    path = emit("demo", {"figure": 1.25}, machine=machine, save=True, out_dir=tmp_path)
    printed = json.loads(capsys.readouterr().out)
    assert path == tmp_path / "demo.json"
    assert json.loads(path.read_text()) == printed == {"figure": 1.25, "machine": machine}
    assert emit("demo2", {}, machine=machine, save=False, out_dir=tmp_path) is None
    assert not (tmp_path / "demo2.json").exists()
    with pytest.raises(ValueError):
        emit("../x", {}, machine=machine, save=True, out_dir=tmp_path)


def test_every_benchmark_script_takes_save():
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        r = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120,
                           cwd=ROOT)
        assert r.returncode == 0, (script.name, r.stderr[-500:])
        assert "--save" in r.stdout, script.name


def test_results_md_numbers_appear_in_the_cited_bench_files():
    rows = cited_rows(RESULTS.read_text(encoding="utf-8"))
    assert len(rows) >= 5, "docs/results.md cites no kept benchmark results"
    for row in rows:
        src = row["source"].strip("`")
        assert re.fullmatch(r"docs/bench/\w+\.json", src), src
        data = json.loads((ROOT / src).read_text(encoding="utf-8"))
        assert set(MACHINE_KEYS) <= set(data["machine"]), src
        quoted = NUM.findall(row["measured"])
        keys = [k.strip().strip("`") for k in row["key"].split(",")]
        assert len(quoted) == len(keys) >= 1, row
        for q, k in zip(quoted, keys):
            assert _matches(q, _get(data, k)), f"{src}: {k} = {_get(data, k)}, results.md quotes {q}"
        (load,) = NUM.findall(row["load"])
        assert _matches(load, data["machine"]["loadavg_at_start"][0]), (src, load)


def test_the_citation_parser_rejects_a_wrong_number():
    # an independent check of the checker: a misquoted figure must not pass
    text = "| figure | measured | key | load | source |\n|---|---|---|---|---|\n| x | 2.5 | a | 0.1 | s |\n"
    (row,) = cited_rows(text)
    assert row["measured"] == "2.5"
    assert _matches("2.5", 2.5) and _matches("2.5", 2.46) and not _matches("2.5", 2.56)
    assert not _matches("2", "2") and not _matches("1", True)
    assert _matches("2.4e-05", 2.404e-05) and not _matches("2.4e-05", 2.404e-09)
    assert NUM.findall("14.28–21.78, 2.4e-05 (load 1.2)") == ["14.28", "21.78", "2.4e-05", "1.2"]


def test_cli_bench_sim_save_keeps_the_result_with_the_machine(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "bench_dir", lambda: tmp_path)
    assert main(["bench", "sim", "--json", "--duration", "0.3", "--repeats", "1", "--save"]) == 0
    printed = json.loads(capsys.readouterr().out)
    kept = json.loads((tmp_path / "sim.json").read_text())
    assert kept == printed and set(MACHINE_KEYS) <= set(kept["machine"])
    assert kept["repeats"] == 1 and kept["fixtures"]["straight"]["sim_s"] == pytest.approx(0.3, abs=0.0125)
    assert main(["bench", "sim", "--repeats", "0"]) != 0
    assert "--repeats" in capsys.readouterr().err


def test_bench_dir_is_this_checkouts_docs_bench():
    assert bench.bench_dir() == ROOT / "docs" / "bench"
    assert (bench.bench_dir() / "sim.json").is_file()
