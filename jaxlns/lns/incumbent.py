"""What one search keeps as it runs: its best plan and when each improvement came, its clock
and the budgets of its sub-solves, and its progress line."""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np


@dataclasses.dataclass
class Incumbent:
    """The best valid plan found so far and when each improvement came (``history``)."""

    regions: np.ndarray | None = None
    objective: float = float("inf")
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    history: list = dataclasses.field(default_factory=list)  # [(seconds, objective)]
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def offer(self, regions, objective, x, u, force: bool = False) -> bool:
        """Keep ``(regions, x, u)`` when it is strictly better (or ``force``: the caller has
        ranked it better by its own rule); True when kept."""
        if objective is None or not np.isfinite(objective):
            return False
        if objective >= self.objective and not force:
            return False
        self.regions = np.asarray(regions, int).copy()
        self.objective = float(objective)
        self.x, self.u = np.asarray(x), np.asarray(u)
        self.history.append((time.perf_counter() - self.t0, self.objective))
        return True

    @property
    def found(self) -> bool:
        return self.regions is not None


class Clock:
    """Wall-clock budget: ``left()`` seconds until the deadline."""

    def __init__(self, time_limit: float):
        self.t0 = time.perf_counter()
        self.limit = float(time_limit)

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return self.limit - self.elapsed()


class SubBudget:
    """Time for the sub-MIQPs of an LNS planner, so that the last one ends by the deadline.

    A sub-MIQP costs more than its solver's time: building the model, cvxpy's compilation and
    its construction of the SCIP model (seconds for a 3-D problem at T = 200), the warm start's
    QP, the polish and check after it. :func:`jaxlns.miqp.solve_miqp` counts all of that
    against the limit it is given, but SCIP cannot start with less than nothing: given less
    time than that overhead, a sub-MIQP overruns it. ``grant`` therefore starts a sub-MIQP only
    when the time left exceeds the overhead last measured (``record``: wall time less SCIP's
    own) by ``MIN_SOLVE_S``; otherwise the planner stops, within its limit. Before the first
    is measured, the overhead is estimated from the size of its model (``problem`` and
    ``free`` entries given: :meth:`first_overhead`)."""

    #: seconds of solver time below which a sub-MIQP is not started
    MIN_SOLVE_S = 0.3
    #: the least overhead assumed before the first sub-MIQP is measured (seconds)
    FIRST_OVERHEAD_S = 0.2
    #: seconds of overhead per region row of a sub-MIQP's model (cvxpy's compilation and its
    #: SCIP model, built row by row): 1.77 s for about 7,500 rows measured (a random-32-32-10
    #: query, 100 boxes, T = 48, 9 free entries; 2-core AMD EPYC VM), with a margin
    OVERHEAD_S_PER_ROW = 2.5e-4
    #: importing cvxpy, which the first sub-MIQP of a process does (1.6 s measured there)
    CVXPY_IMPORT_S = 1.5
    #: seconds kept back for the hand-back after the last sub-MIQP
    MARGIN_S = 0.1

    def __init__(self, clock: Clock, sub_limit: float, problem=None, free: int = 0):
        self.clock, self.sub_limit = clock, float(sub_limit)
        self.overhead = self.FIRST_OVERHEAD_S if problem is None else \
            self.first_overhead(problem, free)
        self._start = None

    @classmethod
    def first_overhead(cls, problem, free: int) -> float:
        """The expected overhead of a sub-MIQP of ``problem`` with ``free`` entries free: its
        region rows (every region's for a free entry, one region's for a fixed one; twice in
        segment mode, where both ends of a segment lie in its region) at
        ``OVERHEAD_S_PER_ROW``, at least ``FIRST_OVERHEAD_S``, and cvxpy's import where this
        process has not imported it yet."""
        rows = np.array([len(r.b) for r in problem.regions], float)
        K = problem.n_assign
        free = min(max(int(free), 0), K)
        n = free * rows.sum() + (K - free) * rows.mean()
        n *= 2 if problem.safety == "segment" else 1
        est = max(cls.FIRST_OVERHEAD_S, cls.OVERHEAD_S_PER_ROW * n)
        return est + (cls.CVXPY_IMPORT_S if "cvxpy" not in sys.modules else 0.0)

    def fits(self) -> bool:
        """Whether a sub-MIQP still fits the time left."""
        return self.clock.left() - self.MARGIN_S - self.overhead >= self.MIN_SOLVE_S

    def grant(self) -> float | None:
        """The time limit of the next sub-MIQP, or None when none fits the time left."""
        if not self.fits():
            return None
        self._start = time.perf_counter()
        return min(self.sub_limit, self.clock.left() - self.MARGIN_S)

    def record(self, result) -> None:
        """Measure the overhead of the sub-MIQP just granted: its wall time less the time
        SCIP itself ran (all of it when the solver says nothing)."""
        if self._start is None:
            return
        took = time.perf_counter() - self._start
        scip = float(((result.stats or {}) if result is not None else {}).get("scip_s", 0.0))
        self.overhead = max(0.0, took - scip)
        self._start = None


class Progress:
    """A one-line progress display on stderr (tqdm), off unless ``enabled``."""

    def __init__(self, enabled: bool, desc: str, total_s: float):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=round(total_s, 1), desc=desc, unit="s", file=sys.stderr,
                            leave=False, bar_format="{desc}: {bar} {n:.0f}/{total:.0f} s "
                            "{postfix}", dynamic_ncols=True)
        self._last = 0.0

    def update(self, elapsed: float, **info) -> None:
        if self.bar is None:
            return
        step = max(0.0, min(elapsed, self.bar.total) - self._last)
        self._last += step
        self.bar.update(step)
        self.bar.set_postfix({k: (f"{v:.5g}" if isinstance(v, float) else v)
                              for k, v in info.items()}, refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
