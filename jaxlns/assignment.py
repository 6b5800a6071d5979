"""Assignments as region paths with switch times, and the moves that keep a trajectory feasible.

An assignment gives each of a problem's ``n_assign`` entries a region (docs/spec.md §1). The
search works on :class:`Candidate`: the region path the assignment visits and its switch times,
converted with :func:`to_regions` and :func:`from_regions`. :func:`switch_windows` and
:func:`slack_moves` read a solved trajectory for the switch times it already allows, which
batched-lns, the map policies and the route MDP all use; :func:`default_assignment` is the
assignment any search may start from (and that compiles a shape).
"""

from __future__ import annotations

import dataclasses
import operator

import numpy as np

from jaxlns.graph import goal_regions, path_to_assignment, simple_paths, start_regions
from jaxlns.problem import Problem


@dataclasses.dataclass(frozen=True)
class Candidate:
    """An assignment as the region path it visits and its switch times: the entries from
    ``sw[j-1]`` (0 for the first region) up to ``sw[j]`` (``n_assign`` for the last) lie in
    ``path[j]``."""

    path: tuple[int, ...]
    sw: tuple[int, ...]  # len(path) - 1 switch times, strictly increasing in 1..K-1


def to_regions(problem: Problem, c: Candidate) -> np.ndarray:
    """The assignment (``n_assign`` region indices) of ``c`` (as
    :func:`jaxlns.graph.path_to_assignment` with its switch times, without its per-entry
    checks: the search calls this thousands of times a second on long routes)."""
    n = problem.n_assign
    lengths = np.diff(np.r_[0, np.asarray(c.sw, int), n])
    path = np.asarray(c.path, int)
    if len(lengths) != len(path) or lengths.min() < 1 or path.min() < 0 \
            or path.max() >= len(problem.regions):
        return path_to_assignment(problem, list(c.path), np.array(c.sw, int))  # it says why
    return np.repeat(path, lengths)


def from_regions(regions) -> Candidate | None:
    """The candidate of an assignment; None when it visits a region twice (not a path)."""
    r = np.asarray(regions, int)
    cut = np.flatnonzero(np.diff(r)) + 1
    path = tuple(int(v) for v in np.r_[r[0], r[cut]])
    if len(set(path)) != len(path):
        return None
    return Candidate(path, tuple(int(k) for k in cut))


def valid_switches(sw, K: int) -> bool:
    """Whether ``sw`` are strictly increasing switch times in ``1..K-1``."""
    if not sw:
        return True
    return 1 <= sw[0] and sw[-1] <= K - 1 and all(map(operator.lt, sw, sw[1:]))


def default_switches(problem: Problem, path) -> tuple[int, ...]:
    """The distance-proportional switch times of ``path``
    (:func:`jaxlns.graph.path_to_assignment`)."""
    a = path_to_assignment(problem, list(path))
    return tuple(int(k) for k in np.flatnonzero(np.diff(a)) + 1)


def pad_rows(rows: np.ndarray, size: int) -> np.ndarray:
    """``rows`` (n, ...) with its last row repeated up to ``size`` rows (``0 < n <= size``):
    every call of the batched solver at one batch size runs one compiled shape."""
    rows = np.asarray(rows)
    n = len(rows)
    if n >= size:
        return rows
    return np.concatenate([rows, np.repeat(rows[-1:], size - n, axis=0)])


def switch_windows(problem: Problem, c: Candidate, x: np.ndarray) -> tuple[list, list]:
    """``(early, late)``: for each switch of ``c`` between regions ``a`` and ``b``, the
    earliest and latest positions at which every entry between the switch and that position
    lies, on the trajectory ``x`` (T, nx), in the region it would get. ``x`` stays feasible for
    any switch time in ``[early, late]`` (one switch moved, the others kept)."""
    p = x[:, : problem.dim]
    K, path, sw = problem.n_assign, c.path, list(c.sw)
    # 1e-6: optimal points sit on region boundaries (active facets); Clarabel and the
    # batched solver put them there to ~1e-9 either side, and both must classify them alike
    inside = {r: np.all(p @ problem.regions[r].A.T - problem.regions[r].b <= 1e-6, axis=1)
              for r in set(path)}
    if problem.safety == "segment":
        ok = {r: v[:-1] & v[1:] for r, v in inside.items()}
    else:
        ok = inside
    early, late = [], []
    for j in range(len(sw)):
        a, b = path[j], path[j + 1]
        lo = (sw[j - 1] if j > 0 else 0) + 1
        hi = (sw[j + 1] if j + 1 < len(sw) else K) - 1
        e = sw[j]
        while e - 1 >= lo and ok[b][e - 1]:
            e -= 1
        late_j = sw[j]
        while late_j + 1 <= hi and ok[a][late_j]:
            late_j += 1
        early.append(e)
        late.append(late_j)
    return early, late


def slack_moves(problem: Problem, c: Candidate, x: np.ndarray) -> list[Candidate]:
    """Switch times the trajectory ``x`` of ``c`` already allows (:func:`switch_windows`): each
    switch moved to the earliest, latest or middle position of its window, and all of them
    together. ``x`` stays feasible for each such assignment, so each candidate's QP optimum is
    at most ``c``'s: moves that never go uphill."""
    path, sw = c.path, list(c.sw)
    if not sw:
        return []
    early, late = switch_windows(problem, c, x)
    out = []
    for j in range(len(sw)):
        for v in {early[j], late[j], (early[j] + late[j]) // 2}:
            if v != sw[j]:
                s2 = sw.copy()
                s2[j] = v
                out.append(Candidate(path, tuple(s2)))
    for combo in (early, late, [(e + lt) // 2 for e, lt in zip(early, late)]):
        out.append(Candidate(path, tuple(combo)))
    return out


def default_assignment(problem: Problem) -> np.ndarray:
    """The shortest region path (fewest regions) with distance-proportional switch times; where
    no path of overlapping regions joins start and goal within ``n_assign`` entries, a jump from
    a start region to a goal region at the distance-proportional time (a plan in waypoint mode,
    where consecutive waypoints may lie in regions that do not overlap; in segment mode only a
    starting point for a search that may repair it)."""
    paths = simple_paths(problem, max_paths=1)
    if paths and len(paths[0]) <= problem.n_assign:
        return path_to_assignment(problem, paths[0])
    return path_to_assignment(problem, jump_path(problem))


def jump_path(problem: Problem) -> list[int]:
    """``[a start region, a goal region]`` (one region when they coincide or ``n_assign`` is 1):
    a path that ignores the region graph."""
    s, g = start_regions(problem), goal_regions(problem)
    s, g = (s or [0]), (g or [0])
    both = sorted(set(s) & set(g))
    if both:
        return [both[0]]
    return [s[0], g[0]] if problem.n_assign >= 2 else [s[0]]
