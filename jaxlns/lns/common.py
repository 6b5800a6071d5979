"""Pieces every LNS planner shares: the incumbent, the clock, progress output and the report's
FIX_AND_OPTIMIZE (a sub-MIQP over some assignment entries, the others fixed)."""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time

import networkx as nx
import numpy as np

from jaxlns.assignment import default_assignment
from jaxlns.graph import (
    chebyshev_centre,
    path_to_assignment,
    random_path,
    region_graph,
    region_vertices,
    simple_paths,
)
from jaxlns.miqp import solve_miqp
from jaxlns.plan import Plan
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


class SubBudget:
    """Time for the sub-MIQPs of an LNS planner, so that the last one ends by the deadline.

    A sub-MIQP costs more than its solver's time: building the model, cvxpy's compilation and
    its construction of the SCIP model (seconds for a 3-D problem at T = 200), the warm start's
    QP, the polish and check after it. :func:`jaxlns.miqp.solve_miqp` counts all of that
    against the limit it is given, but SCIP cannot start with less than nothing: given less
    time than that overhead, a sub-MIQP overruns it. ``grant`` therefore starts a sub-MIQP only
    when the time left exceeds the overhead last measured (``record``: wall time less SCIP's
    own) by ``MIN_SOLVE_S``; otherwise the planner stops, within its limit."""

    #: seconds of solver time below which a sub-MIQP is not started
    MIN_SOLVE_S = 0.3
    #: overhead assumed before the first sub-MIQP is measured (seconds)
    FIRST_OVERHEAD_S = 0.2
    #: seconds kept back for the hand-back after the last sub-MIQP
    MARGIN_S = 0.1

    def __init__(self, clock: Clock, sub_limit: float):
        self.clock, self.sub_limit = clock, float(sub_limit)
        self.overhead = self.FIRST_OVERHEAD_S
        self._start = None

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

    K, N = problem.n_assign, problem.n_regions
    mask = np.zeros(K, bool)
    mask[free] = True
    allowed = np.zeros((K, N), bool)
    allowed[np.arange(K), current] = True
    allowed[mask] = True
    return solve_miqp(problem, allowed=allowed, time_limit=max(0.2, time_limit),
                      warm_start=current if warm else None, isolate=False,
                      formulation=formulation)


def infeasibility_proof(problem: Problem) -> str | None:
    """Why no plan can exist, read off the region graph; None when the graph proves nothing.

    Segment mode only: there a change of region between consecutive segments puts their shared
    waypoint in both regions, so the regions of any assignment, in order and without repeats,
    walk the region graph from a region holding ``x0`` to one holding ``xf`` in at most
    ``n_assign`` nodes. Start and goal in different components of the graph, or joined only by
    paths of more than ``n_assign`` regions, is then a proof of infeasibility. (In waypoint
    mode consecutive waypoints may lie in regions that do not overlap: never a proof.)

    The proof is taken on a tolerant graph (overlap and containment within SPEC §1's 1e-5,
    with margin), so that no plan passing the check is ruled out by rounding."""
    if problem.safety != "segment":
        return None

    K = problem.n_assign
    paths = simple_paths(problem, max_paths=1)  # fewest regions first
    if paths and len(paths[0]) <= K:
        return None
    n = _tolerant_path_length(problem)
    if n is None:
        return ("no path of overlapping regions joins the start to the goal (segment safety: "
                "consecutive segments' regions must overlap)")
    if n > K:
        return (f"the shortest path of overlapping regions from the start to the goal has {n} "
                f"regions, more than the {K} segments of T={problem.T}")
    return None


def infeasible_plan(problem: Problem, method: str, **stats):
    """The ``"infeasible"`` plan of ``method`` when :func:`infeasibility_proof` holds (its
    reason in ``stats["proof"]``, beside ``stats``), else None: a method's first check."""
    why = infeasibility_proof(problem)
    if why is None:
        return None
    return Plan.empty(method, "infeasible", stats=dict(stats, proof=why))


#: slack of the tolerant graph's tests: twice SPEC §1's 1e-5 (boundary and region rows)
_PROOF_TOL = 2e-5


def _tolerant_path_length(problem: Problem) -> int | None:
    """Fewest regions of a start→goal walk of the region graph, with overlap and start/goal
    containment relaxed to what a plan passing SPEC §1's check could use; None if none."""



    regs = problem.regions
    N = len(regs)
    G = region_graph(problem)  # a fresh graph: relaxed below by the tolerant overlaps

    def near(p, r) -> bool:  # p within the boundary tolerance of a point within r's rows' one
        A, b = np.asarray(r.A, float), np.asarray(r.b, float)
        return bool(np.all(A @ p - b <= _PROOF_TOL * (1.0 + np.linalg.norm(A, axis=1))))

    d = problem.dim
    starts = [i for i in range(N) if near(problem.x0[:d], regs[i])]
    goals = {i for i in range(N) if near(problem.xf[:d], regs[i])}
    boxes = []
    for r in regs:
        v = region_vertices(r)
        boxes.append((v.min(axis=0), v.max(axis=0)) if len(v) else None)
    for i, j in itertools.combinations(range(N), 2):
        if G.has_edge(i, j):
            continue
        if boxes[i] is not None and boxes[j] is not None:
            scale = 1.0 + max(np.abs(boxes[i][1]).max(), np.abs(boxes[j][1]).max())
            if np.any(boxes[i][0] > boxes[j][1] + 1e-3 * scale) \
                    or np.any(boxes[j][0] > boxes[i][1] + 1e-3 * scale):
                continue
        A = np.vstack([regs[i].A, regs[j].A]).astype(float)
        b = np.concatenate([regs[i].b, regs[j].b]).astype(float)
        norms = np.linalg.norm(A, axis=1)
        # a point violating every row by at most 1e-5 violates the normalised rows by at
        # most 1e-5 / |row|: the Chebyshev LP's radius is then >= -1e-5 / min |row|
        _, radius = chebyshev_centre(A, b)
        if -radius <= _PROOF_TOL / max(float(norms[norms > 0].min()), 1e-300) + 1e-9:
            G.add_edge(i, j)
    if not starts:
        return None
    hops = nx.multi_source_dijkstra_path_length(G, starts, weight=None)  # edges from a start
    reached = [hops[g] for g in goals if g in hops]
    return 1 + min(reached) if reached else None


def initial_assignment(problem: Problem, rng: np.random.Generator, tries: int = 8):
    """A first feasible assignment for Algorithm 1: the shortest region paths, then random
    ones, each with distance-proportional switch times, solved by Clarabel. Returns
    ``(regions, QPResult)``; the QP is infeasible when no try succeeded (then ``regions`` is
    the first try, or :func:`default_assignment` when no region path fits ``n_assign``)."""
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
        s = default_assignment(problem)
        return s, solve_fixed(problem, s)
    return first
