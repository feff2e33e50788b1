"""The referee: success, jam, abort and timeout, defined once (DESIGN.md, `docs/design.md`).

The closed loop, the Gym environment's termination and the offline metrics all use
this one rule, streamed tick by tick (`Referee.update`) or replayed on a log
(`judge`), so the three always agree:

* **success**: the head's centreline distance reaches ``exit_s`` within the time
  limit, before any jam or abort;
* **jam**: the best centreline distance reached so far grows by less than
  ``jam_eps_m`` over the last ``jam_window_s`` (backing up and coming back is no
  progress);
* **abort**: the controller's safety supervisor asked to stop;
* **timeout**: none of these before the time limit.

The first event decides the verdict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snakeop.core.errors import check_positive

__all__ = ["RefereeConfig", "Referee", "judge", "OUTCOMES"]

OUTCOMES = ("success", "jam", "abort", "timeout")


@dataclass(frozen=True)
class RefereeConfig:
    """Referee settings (s, m)."""

    time_limit_s: float = 60.0
    jam_window_s: float = 10.0
    jam_eps_m: float = 0.02

    def __post_init__(self) -> None:
        for nm in ("time_limit_s", "jam_window_s", "jam_eps_m"):
            check_positive(nm, getattr(self, nm))


class Referee:
    """Streaming referee on a fixed tick ``dt``.

    Args:
        config: limits.
        exit_s: centreline distance of the exit from the start (m).
        dt: tick length (s).
    """

    def __init__(self, config: RefereeConfig, *, exit_s: float, dt: float) -> None:
        self.config = config
        self.exit_s = float(exit_s)
        self.dt = float(dt)
        self.win = max(1, int(round(config.jam_window_s / dt)))
        self.n_max = int(round(config.time_limit_s / dt))
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.verdict: str | None = None
        self._best = np.full(self.win + 1, -np.inf)  # ring of best-so-far, last win+1 ticks
        self._best_now = -np.inf

    def update(self, head_s: float, *, abort: bool = False) -> str | None:
        """Feed tick ``n``'s head distance (after the step); returns the verdict once decided.

        After a verdict, further calls return it unchanged (the first event decides).
        At the last tick of the time limit an undecided trial becomes ``"timeout"``.
        """
        n = self.n
        self.n += 1
        if self.verdict is not None:
            return self.verdict
        s = float(head_s) if math.isfinite(head_s) else self._best_now
        self._best_now = max(self._best_now, s)
        self._best[n % (self.win + 1)] = self._best_now
        if abort:
            self.verdict = "abort"
        elif s >= self.exit_s:
            self.verdict = "success"
        elif n >= self.win and self._best_now - self._best[(n - self.win) % (self.win + 1)] < self.config.jam_eps_m:
            self.verdict = "jam"
        elif n + 1 >= self.n_max:
            self.verdict = "timeout"
        return self.verdict


def judge(head_s: np.ndarray, *, exit_s: float, dt: float, config: RefereeConfig,
          abort_tick: int | None = None) -> tuple[str, int]:
    """Replay `Referee` on a logged head-distance series; returns (verdict, decisive tick).

    A log that ends before any event and before the time limit is judged ``"timeout"``
    at its last tick (the run was cut short).
    """
    ref = Referee(config, exit_s=exit_s, dt=dt)
    s = np.asarray(head_s, dtype=float)
    for n in range(s.size):
        if ref.update(s[n], abort=abort_tick is not None and n == abort_tick) is not None:
            return ref.verdict, n
    return "timeout", max(0, s.size - 1)
