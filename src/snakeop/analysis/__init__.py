"""Analysis: traversal metrics, the SQLite results store, paired statistics, Table 1 and figures.

Public names are re-exported here; the figure and report modules (matplotlib) load on
first use.
"""

from __future__ import annotations

from typing import Any

from snakeop.analysis.metrics import (
    FAILURE_MODES,
    GAIT_QUALITY_KEYS,
    MetricConfig,
    Outcome,
    summarise,
    traversal_outcome,
    validate_log,
)
from snakeop.analysis.stats import (
    BREAKDOWN_KEYS,
    PairedCI,
    bootstrap_mean_ci,
    breakdown,
    compare_controllers,
    holm,
    paired_bootstrap,
    paired_breakdown,
    paired_change,
    paired_sign_flip_p,
    relative_change,
)
from snakeop.analysis.store import MAIN_METRICS, SCENARIO_KEYS, ResultsStore, TrialRecord, code_version, make_trial_key

__all__ = [
    "FAILURE_MODES",
    "GAIT_QUALITY_KEYS",
    "MetricConfig",
    "Outcome",
    "summarise",
    "traversal_outcome",
    "validate_log",
    "BREAKDOWN_KEYS",
    "PairedCI",
    "bootstrap_mean_ci",
    "breakdown",
    "compare_controllers",
    "holm",
    "paired_bootstrap",
    "paired_breakdown",
    "paired_change",
    "paired_sign_flip_p",
    "relative_change",
    "MAIN_METRICS",
    "SCENARIO_KEYS",
    "ResultsStore",
    "TrialRecord",
    "code_version",
    "make_trial_key",
    "write_report",
    "table1",
    "PAPER_TABLE1",
]

_LAZY = {"write_report": "snakeop.analysis.report", "table1": "snakeop.analysis.report",
         "PAPER_TABLE1": "snakeop.analysis.report"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'snakeop.analysis' has no attribute {name!r}")
