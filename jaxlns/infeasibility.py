"""Proofs of infeasibility read off the region graph: in segment mode, start and goal joined by
no path of overlapping regions short enough for the horizon. Every method checks this first."""

from __future__ import annotations

import itertools

import networkx as nx
import numpy as np

from jaxlns.graph import chebyshev_centre, region_graph, region_vertices, simple_paths
from jaxlns.plan import Plan
from jaxlns.problem import Problem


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
