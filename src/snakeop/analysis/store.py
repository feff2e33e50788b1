"""SQLite results store: one row per traversal, safe to kill and resume.

A campaign computes the trial keys it wants, asks ``store.pending(keys)`` for those not
yet done, runs them and inserts one `TrialRecord` per finished traversal. The store is
in WAL mode with ``synchronous=FULL``; every insert is a single atomic
``INSERT OR IGNORE`` on the unique trial key (campaign | controller | scenario id |
seed), so a campaign killed at any instant (``kill -9`` included) loses at most the
traversal in flight and, on resume, neither loses nor duplicates a row. Several
processes may write at once (SQLite serialises them; writers wait up to ``timeout_s``).

Table ``traversals``: identity (``trial_key``, ``campaign``, ``controller``,
``scenario_id``, ``seed``), the scenario (`SCENARIO_KEYS`), the main metrics as
columns (`MAIN_METRICS`, NaN stored as NULL), every metric as JSON
(``metrics_json``), provenance (``code_version``, ``mjcf_hash``, ``config_json``) and
a UTC ``timestamp``. Table ``physical_limit`` (fixture, clearance, best_speed m/s)
holds an optional physical-limit reference for the report.

Table ``campaigns`` (name, identity JSON) pins what a campaign name means (its design
and loop settings), so a name cannot silently be reused for another campaign. Table
``claims`` (trial_key, owner, heartbeat) lets several processes share one campaign:
a process claims pending trials in one ``BEGIN IMMEDIATE`` transaction (`claim`),
keeps its claims alive (`heartbeat`) and releases them (`release`); a claim whose
owner process is gone, or whose heartbeat is older than ``stale_s``, may be taken over.

``ResultsStore(path, readonly=True)`` opens an existing store without writing to it
(SQLite ``mode=ro``): what readers such as the report use. A file that is not a
SQLite database, or a database without this schema, is a `StoreError` naming the path.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import math
import os
import socket
import sqlite3
import subprocess
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

__all__ = [
    "SCENARIO_KEYS",
    "MAIN_METRICS",
    "TrialRecord",
    "ResultsStore",
    "StoreError",
    "claim_owner",
    "make_trial_key",
    "code_version",
]

# scenario columns: name -> SQL type
_SCENARIO_COLS = {
    "fixture": "TEXT",
    "clearance": "REAL",
    "width_m": "REAL",
    "friction": "REAL",
    "bend_radius_m": "REAL",
    "payload_kg": "REAL",
    "payload_offset_m": "REAL",
    "sensor_condition": "TEXT",
    "disturbance": "TEXT",
}
SCENARIO_KEYS = tuple(_SCENARIO_COLS)
# metrics kept as columns (the rest live in metrics_json)
_METRIC_COLS = {
    "success": "REAL",
    "failure_mode": "TEXT",
    "speed_m_s": "REAL",
    "completion_time_s": "REAL",
    "distance_m": "REAL",
    "cost": "REAL",
    "slip_events_per_m": "REAL",
    "current_limit_any": "REAL",
    "pressure_imbalance": "REAL",
    "endpoint_error_m": "REAL",
    "recovery_distance_m": "REAL",
    "latency_mean_ms": "REAL",
    "latency_p99_ms": "REAL",
}
MAIN_METRICS = tuple(_METRIC_COLS)
_ID_COLS = ("trial_key", "campaign", "controller", "scenario_id", "seed")
_PROV_COLS = ("metrics_json", "code_version", "mjcf_hash", "config_json", "timestamp")
_ALL_COLS = _ID_COLS + SCENARIO_KEYS + MAIN_METRICS + _PROV_COLS
_SEP = "|"
_SCHEMA_VERSION = 1


class StoreError(ValueError):
    """A results store that cannot be opened or is not a snakeop results store."""


def claim_owner() -> str:
    """This process as a claim owner: ``host:pid``."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _owner_alive(owner: str) -> bool | None:
    """True/False for an owner on this host (its pid runs or not); None for another host."""
    host, _, pid = owner.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def make_trial_key(campaign: str, controller: str, scenario_id: str, seed: int) -> str:
    """The unique key of one traversal: ``campaign|controller|scenario_id|seed``.

    Raises:
        ValueError: a part is empty or contains ``|``, or seed is not an int ≥ 0.
    """
    for name, v in (("campaign", campaign), ("controller", controller), ("scenario_id", scenario_id)):
        if not isinstance(v, str) or not v or _SEP in v:
            raise ValueError(f"{name} must be a non-empty string without {_SEP!r}, got {v!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return _SEP.join((campaign, controller, scenario_id, str(seed)))


def code_version() -> str:
    """``snakeop <version>`` plus ``+g<commit>`` when run from a git checkout with commits."""
    try:
        ver = importlib.metadata.version("snakeop")
    except importlib.metadata.PackageNotFoundError:
        ver = "unknown"
    out = f"snakeop {ver}"
    try:
        sha = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=Path(__file__).parent,
                             capture_output=True, text=True, timeout=5)
        if sha.returncode == 0 and sha.stdout.strip():
            out += f"+g{sha.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _clean(v: Any) -> Any:
    """JSON-able scalar: numpy scalars to Python; non-finite floats stay (NaN/inf JSON)."""
    if hasattr(v, "item") and callable(v.item):
        v = v.item()
    return v


@dataclass(frozen=True)
class TrialRecord:
    """One finished traversal, ready for `ResultsStore.insert`.

    Attributes:
        campaign, controller, scenario_id: identity strings (no ``|``).
        seed: the trial seed (≥ 0).
        scenario: scenario parameters, a subset of `SCENARIO_KEYS` (unknown keys are errors).
        metrics: the metric row (e.g. `snakeop.analysis.metrics.summarise`); floats or str.
        code_version: code version string (default: `code_version()` at insert time).
        mjcf_hash: hash of the scene's MJCF.
        config: the run's configuration (JSON-serialisable).
    """

    campaign: str
    controller: str
    scenario_id: str
    seed: int
    scenario: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)
    code_version: str | None = None
    mjcf_hash: str = ""
    config: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        make_trial_key(self.campaign, self.controller, self.scenario_id, self.seed)
        unknown = sorted(set(self.scenario) - set(SCENARIO_KEYS))
        if unknown:
            raise ValueError(f"unknown scenario key(s): {', '.join(unknown)} (valid: {', '.join(SCENARIO_KEYS)})")
        for k, v in self.metrics.items():
            v = _clean(v)
            if not isinstance(k, str) or not (v is None or isinstance(v, (int, float, str))):
                raise ValueError(f"metric {k!r} must be a float, int, str or None, got {type(v).__name__}")

    @property
    def trial_key(self) -> str:
        return make_trial_key(self.campaign, self.controller, self.scenario_id, self.seed)


def _short(v: Any, n: int = 160) -> str:
    text = json.dumps(v, sort_keys=True, default=str)
    return text if len(text) <= n else text[: n - 3] + "..."


def _sql_value(v: Any) -> Any:
    v = _clean(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class ResultsStore:
    """The SQLite results store (see the module docstring).

    Args:
        path: database file (created with its schema if absent).
        timeout_s: how long a writer waits for another process's lock (s).

    Use as a context manager or call `close`.
    """

    def __init__(self, path: str | Path, *, timeout_s: float = 60.0, readonly: bool = False) -> None:
        if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s <= 3600):
            raise ValueError(f"timeout_s={timeout_s!r} is outside its valid range (0, 3600]")
        self.path = Path(path)
        self.readonly = bool(readonly)
        self._in_batch = False
        if self.path.is_dir():
            raise StoreError(f"results store {self.path} is a directory, not a SQLite file")
        if self.readonly:
            if not self.path.is_file():
                raise StoreError(f"results store {self.path} does not exist")
            # no -wal beside it: nothing can be pending, so open immutable (SQLite then creates no -wal/-shm)
            live = Path(f"{self.path}-wal").exists()
            uri = f"file:{self.path.resolve().as_posix()}?mode=ro" + ("" if live else "&immutable=1")
            try:
                self._conn = sqlite3.connect(uri, uri=True, timeout=timeout_s, isolation_level=None)
                names = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            except sqlite3.DatabaseError as exc:
                raise StoreError(f"results store {self.path} is not a readable SQLite database ({exc})") from None
            if "traversals" not in names:
                self._conn.close()
                raise StoreError(f"results store {self.path} is not a snakeop results store "
                                 f"(no traversals table{'; the file is empty' if not names else ''})")
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"results store {self.path}: cannot create its folder ({exc.strerror or exc})") from None
        try:
            self._conn = sqlite3.connect(str(self.path), timeout=timeout_s, isolation_level=None)
            if self._conn.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._create()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"results store {self.path} is not a usable SQLite database ({exc}): "
                             "give another --store") from None

    # ------------------------------------------------------------------ schema
    def _create(self) -> None:
        cols = ["trial_key TEXT PRIMARY KEY", "campaign TEXT NOT NULL", "controller TEXT NOT NULL",
                "scenario_id TEXT NOT NULL", "seed INTEGER NOT NULL"]
        cols += [f"{k} {t}" for k, t in _SCENARIO_COLS.items()]
        cols += [f"{k} {t}" for k, t in _METRIC_COLS.items()]
        cols += ["metrics_json TEXT NOT NULL", "code_version TEXT", "mjcf_hash TEXT", "config_json TEXT",
                 "timestamp TEXT NOT NULL"]
        with self._write():
            self._conn.execute(f"CREATE TABLE IF NOT EXISTS traversals ({', '.join(cols)})")
            self._conn.execute("CREATE INDEX IF NOT EXISTS traversals_cc ON traversals (campaign, controller)")
            self._conn.execute("CREATE TABLE IF NOT EXISTS physical_limit (fixture TEXT NOT NULL, "
                               "clearance REAL NOT NULL, best_speed REAL NOT NULL, PRIMARY KEY (fixture, clearance))")
            self._conn.execute("CREATE TABLE IF NOT EXISTS store_meta (key TEXT PRIMARY KEY, value TEXT)")
            self._conn.execute("CREATE TABLE IF NOT EXISTS campaigns (name TEXT PRIMARY KEY, identity TEXT NOT NULL)")
            self._conn.execute("CREATE TABLE IF NOT EXISTS claims (trial_key TEXT PRIMARY KEY, owner TEXT NOT NULL, "
                               "heartbeat REAL NOT NULL)")
            self._conn.execute("INSERT OR IGNORE INTO store_meta VALUES ('schema_version', ?)",
                               (str(_SCHEMA_VERSION),))

    @contextlib.contextmanager
    def _write(self) -> Iterator[None]:
        if self.readonly:
            raise StoreError(f"results store {self.path} was opened read-only")
        if self._in_batch:
            yield
            return
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise
        self._conn.execute("COMMIT")

    @contextlib.contextmanager
    def batch(self) -> Iterator["ResultsStore"]:
        """One transaction: every insert inside commits together, or none does."""
        if self._in_batch:
            raise RuntimeError("ResultsStore.batch() does not nest")
        with self._write():
            self._in_batch = True
            try:
                yield self
            finally:
                self._in_batch = False

    # ------------------------------------------------------------------ writes
    def insert(self, record: TrialRecord) -> bool:
        """Insert one traversal unless its trial key is already present.

        Returns:
            True if the row was new, False if the key was already done (nothing changes).
        """
        if not isinstance(record, TrialRecord):
            raise ValueError(f"record must be a TrialRecord, got {type(record).__name__}")
        metrics = {k: _clean(v) for k, v in record.metrics.items()}
        values = [record.trial_key, record.campaign, record.controller, record.scenario_id, record.seed]
        values += [_sql_value(record.scenario.get(k)) for k in SCENARIO_KEYS]
        values += [_sql_value(metrics.get(k)) for k in MAIN_METRICS]
        values += [
            json.dumps(metrics, sort_keys=True),
            record.code_version if record.code_version is not None else code_version(),
            record.mjcf_hash,
            json.dumps(record.config, sort_keys=True, default=str) if record.config is not None else None,
            datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
        ]
        sql = (f"INSERT OR IGNORE INTO traversals ({', '.join(_ALL_COLS)}) "
               f"VALUES ({', '.join('?' * len(_ALL_COLS))})")
        cur = self._conn.execute(sql, values)
        return cur.rowcount == 1

    def insert_many(self, records: Iterable[TrialRecord]) -> int:
        """Insert several traversals in one transaction; returns how many were new."""
        with self.batch():
            return sum(self.insert(r) for r in records)

    def set_physical_limit(self, fixture: str, clearance: float, best_speed: float) -> None:
        """Record the physical-limit reference speed (m/s) of a fixture at a clearance."""
        if not (isinstance(best_speed, (int, float)) and math.isfinite(best_speed) and best_speed > 0):
            raise ValueError(f"best_speed={best_speed!r} must be a finite speed > 0 (m/s)")
        with self._write():
            self._conn.execute("INSERT OR REPLACE INTO physical_limit VALUES (?, ?, ?)",
                               (str(fixture), float(clearance), float(best_speed)))

    # ------------------------------------------------------------------ campaigns and claims
    def pin_campaign(self, name: str, identity: Mapping[str, Any]) -> None:
        """Record what campaign ``name`` means, or refuse if the store pins it to something else.

        Raises:
            StoreError: ``name`` is pinned to another identity; the message names each
                differing key with its stored and its new value.
        """
        new = json.loads(json.dumps(dict(identity), sort_keys=True, default=str))
        with self._write():
            row = self._conn.execute("SELECT identity FROM campaigns WHERE name = ?", (name,)).fetchone()
            if row is None:
                self._conn.execute("INSERT INTO campaigns VALUES (?, ?)", (name, json.dumps(new, sort_keys=True)))
                return
        old = json.loads(row[0])
        diff = [f"{k}: stored {_short(old.get(k))}, now {_short(new.get(k))}" for k in sorted(set(old) | set(new))
                if old.get(k) != new.get(k)]
        if diff:
            raise StoreError(f"campaign {name!r} in {self.path} was run with another design: {'; '.join(diff)}. "
                             "Choose another campaign name (--name) or store")

    def claim(self, keys: Iterable[str], *, owner: str | None = None, stale_s: float = 120.0) -> tuple[list[str], dict[str, int]]:
        """Claim the pending ``keys`` for ``owner`` in one transaction.

        A key already stored is skipped; a key claimed by another owner is left to it
        unless that owner's process is gone (same host) or its heartbeat is older than
        ``stale_s``.

        Returns:
            (keys now claimed by ``owner``, in the given order; {other owner: keys it holds}).
        """
        owner = owner or claim_owner()
        keys = list(dict.fromkeys(keys))
        now = time.time()
        mine: list[str] = []
        others: dict[str, int] = {}
        with self._write():
            pend = set(self.pending(keys))
            held = {}
            for i in range(0, len(keys), 500):
                chunk = keys[i: i + 500]
                held.update({k: (o, hb) for k, o, hb in self._conn.execute(
                    f"SELECT trial_key, owner, heartbeat FROM claims WHERE trial_key IN "
                    f"({', '.join('?' * len(chunk))})", chunk)})
            alive: dict[str, bool] = {}
            for k in keys:
                if k not in pend:
                    continue
                if k in held and held[k][0] != owner:
                    o, hb = held[k]
                    if o not in alive:
                        alive[o] = _owner_alive(o) is not False and now - hb <= stale_s
                    if alive[o]:
                        others[o] = others.get(o, 0) + 1
                        continue
                mine.append(k)
            self._conn.executemany("INSERT OR REPLACE INTO claims VALUES (?, ?, ?)",
                                   [(k, owner, now) for k in mine])
        return mine, others

    def heartbeat(self, owner: str | None = None) -> None:
        """Refresh the heartbeat of ``owner``'s claims."""
        with self._write():
            self._conn.execute("UPDATE claims SET heartbeat = ? WHERE owner = ?", (time.time(), owner or claim_owner()))

    def release(self, owner: str | None = None) -> None:
        """Drop every claim of ``owner`` (done or abandoned trials alike)."""
        with self._write():
            self._conn.execute("DELETE FROM claims WHERE owner = ?", (owner or claim_owner(),))

    def claims(self) -> dict[str, str]:
        """Current claims: trial key -> owner."""
        return dict(self._conn.execute("SELECT trial_key, owner FROM claims"))

    # ------------------------------------------------------------------ reads
    def done_keys(self, campaign: str | None = None) -> set[str]:
        """Trial keys already stored (optionally of one campaign)."""
        if campaign is None:
            cur = self._conn.execute("SELECT trial_key FROM traversals")
        else:
            cur = self._conn.execute("SELECT trial_key FROM traversals WHERE campaign = ?", (campaign,))
        return {r[0] for r in cur}

    def pending(self, keys: Iterable[str]) -> list[str]:
        """The keys not yet stored, in their given order, without repeats."""
        keys = list(dict.fromkeys(keys))
        done: set[str] = set()
        for i in range(0, len(keys), 500):
            chunk = keys[i: i + 500]
            cur = self._conn.execute(
                f"SELECT trial_key FROM traversals WHERE trial_key IN ({', '.join('?' * len(chunk))})", chunk)
            done.update(r[0] for r in cur)
        return [k for k in keys if k not in done]

    def count(self, campaign: str | None = None) -> int:
        """Number of stored traversals (optionally of one campaign)."""
        if campaign is None:
            return int(self._conn.execute("SELECT COUNT(*) FROM traversals").fetchone()[0])
        return int(self._conn.execute("SELECT COUNT(*) FROM traversals WHERE campaign = ?",
                                      (campaign,)).fetchone()[0])

    def rows(self, *, campaign: str | None = None, controller: str | None = None) -> list[dict[str, Any]]:
        """Stored traversals as dicts: columns, every metric from the JSON, and ``config``.

        Metric columns stored as NULL come back as NaN (text columns as None).
        """
        where, args = [], []
        if campaign is not None:
            where.append("campaign = ?")
            args.append(campaign)
        if controller is not None:
            where.append("controller = ?")
            args.append(controller)
        sql = f"SELECT {', '.join(_ALL_COLS)} FROM traversals"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY campaign, controller, scenario_id, seed"
        out = []
        for r in self._conn.execute(sql, args):
            d = dict(zip(_ALL_COLS, r))
            metrics = json.loads(d.pop("metrics_json"))
            cfg = d.pop("config_json")
            for k, v in metrics.items():
                d.setdefault(k, v)
            for k, t in {**_SCENARIO_COLS, **_METRIC_COLS}.items():
                if t == "REAL" and d[k] is None:
                    d[k] = math.nan
            d["config"] = json.loads(cfg) if cfg else None
            out.append(d)
        return out

    def physical_limits(self) -> list[dict[str, Any]]:
        """The physical-limit table as dicts (fixture, clearance, best_speed)."""
        cur = self._conn.execute("SELECT fixture, clearance, best_speed FROM physical_limit "
                                 "ORDER BY fixture, clearance")
        return [dict(fixture=f, clearance=c, best_speed=b) for f, c, b in cur]

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> "ResultsStore":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
