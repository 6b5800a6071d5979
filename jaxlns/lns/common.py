"""Pieces every LNS planner shares: the incumbent, the clock, progress output and the report's
FIX_AND_OPTIMIZE (a sub-MIQP over some assignment entries, the others fixed)."""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from jaxlns.problem import Problem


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


def fix_and_optimize(
    problem: Problem,
    current: np.ndarray,
    free: np.ndarray,
    time_limit: float,
    warm: bool = True,
    formulation: str = "bigm",
):
    """FIX_AND_OPTIMIZE of the report's Algorithm 1: the MIQP over the entries ``free``
    (bool (n_assign,) or indices), every other entry fixed to ``current``; warm-started from
    ``current`` when ``warm``. Runs in this process (no child start-up per call: LNS makes many
    small calls; SCIP's NLP path stays disabled). Returns a :class:`jaxlns.miqp.MIQPResult`."""
    from jaxlns.miqp import solve_miqp

    K, N = problem.n_assign, problem.n_regions
    mask = np.zeros(K, bool)
    mask[free] = True
    allowed = np.zeros((K, N), bool)
    allowed[np.arange(K), current] = True
    allowed[mask] = True
    return solve_miqp(problem, allowed=allowed, time_limit=max(0.2, time_limit),
                      warm_start=current if warm else None, isolate=False,
                      formulation=formulation)


def initial_assignment(problem: Problem, rng: np.random.Generator, tries: int = 8):
    """A first feasible assignment for Algorithm 1: the shortest region paths, then random
    ones, each with distance-proportional switch times, solved by Clarabel. Returns
    ``(regions, QPResult)``; the QP is infeasible when no try succeeded."""
    from jaxlns.graph import path_to_assignment, random_path, simple_paths
    from jaxlns.qp.reference import solve_fixed

    paths = simple_paths(problem, max_paths=tries)
    while len(paths) < tries:
        p = random_path(problem, rng)
        if p is None:
            break
        paths.append(p)
    first = None
    for p in paths:
        if len(p) > problem.n_assign:
            continue
        s = path_to_assignment(problem, p)
        r = solve_fixed(problem, s)
        if first is None:
            first = (s, r)
        if r.status == "optimal":
            return s, r
    if first is None:
        raise ValueError("no path of overlapping regions joins the start to the goal")
    return first
