"""The reachable-ceiling table: read it, look a scene cell up, ask whether it is passable.

The table (``snakeop/assets/ceiling.csv``, written by `snakeop.experiments.ceiling`)
has one row per scene cell (fixture × clearance κ × friction μ, elbows also × bend
radius): the best gait a privileged search found for the cell, the progress it makes,
and whether it passes the exit within the time limit in a full-length verification
run. A cell is *passable* only if that verification succeeded; a cell nobody can pass
is evidence that a controller's failure there is physics, not control.

This module only reads (analysis may not import experiments); `COLUMNS` is the schema
both sides share.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable, Mapping

from snakeop.core.errors import SpecError

__all__ = ["COLUMNS", "PARAM_KEYS", "CeilingRow", "CeilingTable", "cell_id", "load_ceiling", "read_rows",
           "table_supervised", "DEFAULT_PATH", "SUPERVISED_PATH"]

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "assets" / "ceiling.csv"
#: The same cells verified under the safety supervisor (`snakeop ceiling --supervised`).
SUPERVISED_PATH = DEFAULT_PATH.with_name("ceiling_supervised.csv")

#: The searched gait parameters, in the order the search vector holds them.
PARAM_KEYS = ("amplitude_rad", "phase_lag_rad", "frequency_hz", "modulation", "log_stiffness", "steer_gain")

#: Column order of the CSV (one row per cell).
COLUMNS = (
    "cell_id", "fixture", "clearance", "friction", "bend_radius_m", "length_m", "time_limit_s",
    "status", "passable", "outcome", "time_to_exit_s", "progress_m", "jam_head_s", "screen_speed_m_s",
    *PARAM_KEYS,
    "population", "iterations", "horizon_s", "n_screen", "screen_sim_s", "n_verify", "verify_sim_s",
    "wall_s", "seed", "code_version", "note",
)

_FLOAT = {"clearance", "friction", "bend_radius_m", "length_m", "time_limit_s", "time_to_exit_s", "progress_m",
          "jam_head_s", "screen_speed_m_s", *PARAM_KEYS, "horizon_s", "screen_sim_s", "verify_sim_s", "wall_s"}
_INT = {"population", "iterations", "n_screen", "n_verify", "seed"}
_BOOL = {"passable"}


def cell_id(fixture: str, clearance: float, friction: float, bend_radius_m: float | None = None) -> str:
    """Stable key of a cell, e.g. ``elbow/k1.8/mu0.24/R0.7`` (``R-`` for fixtures without a bend)."""
    r = "-" if bend_radius_m is None or (isinstance(bend_radius_m, float) and math.isnan(bend_radius_m)) \
        else f"{float(bend_radius_m):g}"
    return f"{fixture}/k{float(clearance):g}/mu{float(friction):g}/R{r}"


@dataclass(frozen=True)
class CeilingRow:
    """One cell of the table (NaN where a value does not apply, e.g. ``time_to_exit_s`` of a jam)."""

    cell_id: str
    fixture: str
    clearance: float
    friction: float
    bend_radius_m: float
    length_m: float
    time_limit_s: float
    status: str  # "ok", "unbuildable" (the scene cannot be built), "error"
    passable: bool
    outcome: str  # the verification run's referee verdict ("success", "jam", "timeout"), "" if none ran
    time_to_exit_s: float
    progress_m: float  # best head centreline distance of the verification run (m)
    jam_head_s: float  # head distance where progress stopped (outcome "jam"), else NaN
    screen_speed_m_s: float  # best short-horizon progress rate of the screen
    amplitude_rad: float
    phase_lag_rad: float
    frequency_hz: float
    modulation: float
    log_stiffness: float
    steer_gain: float
    population: int
    iterations: int
    horizon_s: float
    n_screen: int
    screen_sim_s: float
    n_verify: int
    verify_sim_s: float
    wall_s: float
    seed: int
    code_version: str
    note: str

    @property
    def params(self) -> dict[str, float]:
        """The best gait's parameters (`PARAM_KEYS`)."""
        return {k: getattr(self, k) for k in PARAM_KEYS}

    @classmethod
    def from_record(cls, rec: Mapping[str, Any]) -> "CeilingRow":
        """Parse one CSV record (strings) or a dict of values; unknown or missing columns are errors."""
        missing = [c for c in COLUMNS if c not in rec]
        extra = [c for c in rec if c not in COLUMNS]
        if missing or extra:
            raise SpecError(f"ceiling row: missing columns {missing}, unknown columns {extra}")
        kw = {f.name: _parse(f.name, rec[f.name]) for f in fields(cls)}
        return cls(**kw)

    def to_record(self) -> dict[str, str]:
        """The CSV record (strings) of this row."""
        return {c: _format(getattr(self, c)) for c in COLUMNS}


def _parse(name: str, v: Any) -> Any:
    if name in _BOOL:
        if isinstance(v, bool):
            return v
        if str(v) not in ("True", "False"):
            raise SpecError(f"ceiling row: {name} must be True or False, got {v!r}")
        return str(v) == "True"
    if name in _INT:
        return int(v)
    if name in _FLOAT:
        return math.nan if v in ("", None) else float(v)
    return "" if v is None else str(v)


def _format(v: Any) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class CeilingTable:
    """The rows of a ceiling CSV, keyed by `cell_id`.

    ``supervised``: whether the cells were verified under the safety supervisor (True),
    open loop (False) or unknown (None: no run record beside the CSV).
    """

    def __init__(self, rows: Iterable[CeilingRow], *, supervised: bool | None = None) -> None:
        self.supervised = supervised
        self.rows: dict[str, CeilingRow] = {}
        for r in rows:
            self.rows[r.cell_id] = r  # a later row of a cell (a rerun) supersedes an earlier one

    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def lookup(self, fixture: str, clearance: float, friction: float,
               bend_radius_m: float | None = None) -> CeilingRow | None:
        """The row of a cell, or None if the table does not have it."""
        return self.rows.get(cell_id(fixture, clearance, friction, bend_radius_m if fixture == "elbow" else None))

    def passable(self, fixture: str, clearance: float, friction: float, bend_radius_m: float | None = None) -> bool:
        """Whether the best gait found passes the cell's exit in time.

        Raises:
            SpecError: the table has no row for the cell (unknown is not impassable).
        """
        row = self.lookup(fixture, clearance, friction, bend_radius_m)
        if row is None:
            raise SpecError(f"the ceiling table has no cell {cell_id(fixture, clearance, friction, bend_radius_m)}")
        return row.passable


def read_rows(path: str | Path) -> list[CeilingRow]:
    """Every row of a ceiling CSV, in file order (a missing file has none)."""
    path = Path(path)
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as fh:
        rd = csv.DictReader(fh)
        if rd.fieldnames is None:
            return []
        if tuple(rd.fieldnames) != COLUMNS:
            raise SpecError(f"{path.name}: columns {rd.fieldnames} are not the ceiling table's {list(COLUMNS)}")
        return [CeilingRow.from_record(rec) for rec in rd]


def table_supervised(csv_path: str | Path) -> bool | None:
    """Whether the table's cells were verified under the safety supervisor, from the run record
    beside it (``<table>.json``, one entry per `snakeop ceiling` call; a run recorded before the
    option existed verified open loop). None when there is no record.

    Raises:
        SpecError: the record is not readable, or its runs verified both ways.
    """
    meta_path = Path(csv_path).with_suffix(".json")
    if not meta_path.exists():
        return None
    try:
        runs = json.loads(meta_path.read_text(encoding="utf-8"))["runs"]
        flags = {bool(r["config"].get("supervised", False)) for r in runs}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise SpecError(f"{meta_path.name}: not a ceiling run record ({exc})") from None
    if len(flags) > 1:
        raise SpecError(f"{meta_path.name}: its runs verified both with and without the supervisor")
    return flags.pop() if flags else None


def load_ceiling(path: str | Path | None = None) -> CeilingTable:
    """The ceiling table at ``path`` (default: the shipped ``snakeop/assets/ceiling.csv``)."""
    path = DEFAULT_PATH if path is None else Path(path)
    return CeilingTable(read_rows(path), supervised=table_supervised(path))
