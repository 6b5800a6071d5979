"""Window moves: batched-lns's local search of a long route on a box map, one window of the
trajectory at a time.

A move of a long route (a switch time shifted, a region dropped, a short re-route) changes the
assignment in a few segments; the optimal trajectory changes near them and hardly elsewhere.
Its QP over a window of :data:`WINDOW` waypoints around the change, with the base
trajectory's ``(x, u)`` held at both ends of the window (:meth:`jaxlns.qp.ipm.BoxSolver.
solve_windows`), costs ``O(W)`` instead of ``O(T)``; its optimum joined to the base outside
the window is a feasible trajectory of the moved assignment (the trapezoid dynamics are
Markov in ``z = x - N u``, which ``x`` and ``u`` at an end fix), so its energy is an upper
bound on that assignment's optimum: an improvement found is an improvement made. Moves whose
windows do not overlap change the trajectory in disjoint places, so their gains add up
exactly, and one sweep takes all of its improving moves that fit side by side, greedily by
gain (:func:`compose`). A window's answer is kept until the base changes inside it.

bench/windows.py measures the windows against full QPs on the maze's routes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxlns.problem import Problem

#: waypoints of a window (bench/windows.py: at 48 the window's gain is within 1e-4 of the full
#: QP's on the maze's switch moves, at 32 within 1%)
WINDOW = 48
#: a move's changed segments lie at least this far inside its window
MARGIN = 12
#: a route's windows are searched from this horizon on (a shorter one is a few windows: the
#: full QP is as cheap)
MIN_T = 3 * WINDOW
#: one sweep solves windows in batches until one of this many batches found a gain
SWEEP_BATCHES = 8
#: a window's known answer holds while the base trajectory in it moves less than this
#: (relative to its largest coordinate)
BASE_TOL = 1e-9


class Move(NamedTuple):
    """An improving move: its gain (the base's energy minus the moved one's), its window's
    first waypoint ``t0``, the window's assignment entries (``W - 1`` segments or ``W``
    waypoints from ``t0``) and its trajectory ``x`` (W, nx), ``u`` (W, nu)."""

    gain: float
    t0: int
    regions: np.ndarray
    x: np.ndarray
    u: np.ndarray


def energy(problem: Problem, u: np.ndarray) -> np.ndarray:
    """Each waypoint's ``u_t^T R u_t`` (T,): the objective's terms (SPEC §1)."""
    return np.einsum("ti,ij,tj->t", u, np.asarray(problem.R, float), u)


def entries(problem: Problem, W: int = WINDOW) -> int:
    """Assignment entries in a window of ``W`` waypoints."""
    return W - 1 if problem.safety == "segment" else W


def window_start(problem: Problem, changed: np.ndarray, W: int = WINDOW,
                 margin: int = MARGIN) -> int | None:
    """The first waypoint of the window of ``W`` waypoints centred on the changed assignment
    entries ``changed`` (sorted indices), or None when they do not fit ``margin`` inside it
    (or inside the trajectory's ends, where those are nearer)."""
    t0, fits = _starts(problem, np.array([changed[0]]), np.array([changed[-1]]), W, margin)
    return int(t0[0]) if fits[0] else None


def _starts(problem: Problem, a: np.ndarray, b: np.ndarray, W: int, margin: int = MARGIN):
    """:func:`window_start` of the changes from entry ``a`` to entry ``b`` (arrays): the
    starts, and whether each change fits."""
    T = problem.T
    last = b + 1 if problem.safety == "segment" else b  # the last waypoint a change touches
    t0 = np.clip((a + last) // 2 - W // 2, 0, T - W)
    fits = (a - t0 >= np.minimum(margin, a)) \
        & ((t0 + W - 1) - last >= np.minimum(margin, T - 1 - last))
    return t0, fits


def assignment_windows(problem: Problem, base: np.ndarray, cands, W: int = WINDOW):
    """``[(t0, the window's entries)]`` of the assignments ``cands`` (each n_assign) that
    differ from ``base`` within one window."""
    n_win = entries(problem, W)
    out = []
    for a in cands:
        changed = np.flatnonzero(a != base)
        if len(changed):
            t0 = window_start(problem, changed, W)
            if t0 is not None:
                out.append((t0, a[t0 : t0 + n_win]))
    return out


def shift_windows(problem: Problem, path, sw, pressure: np.ndarray, steps=(1, 2),
                  blocks=(1, 2, 3, 6), W: int = WINDOW):
    """``[(t0, the window's entries)]`` of the route ``path``'s switch times ``sw`` shifted
    by each of ``+-steps``, alone and in blocks of consecutive switches, where the result
    is valid (strictly increasing in ``1..n_assign-1``) and fits a window; the moves of the
    switches under most ``pressure`` (n_switches,) first. The same moves as
    :meth:`jaxlns.lns.candidates.CandidateSearch.pressed_shifts` makes, built in windows
    (a long route's thousands of moves as whole assignments cost the search more than
    their windows' QPs)."""
    K, n_win = problem.n_assign, entries(problem, W)
    sw, path = np.asarray(sw, int), np.asarray(path, int)
    n = len(sw)
    if not n:
        return []
    rank = np.empty(n, int)
    rank[np.argsort(-np.asarray(pressure), kind="stable")] = np.arange(n)
    ext = np.r_[0, sw, K]  # the neighbours of the first and the last switch
    keys, j0s, ws, ds = [], [], [], []
    for w in blocks:
        if w > n:
            continue
        j0 = np.arange(n - w + 1)
        key = np.lib.stride_tricks.sliding_window_view(rank, w).min(axis=1)
        for d in [v for s in steps for v in (-s, s)]:
            first, last = sw[j0] + d, sw[j0 + w - 1] + d
            ok = (first > ext[j0]) & (last < ext[j0 + w + 1]) & (first >= 1) & (last <= K - 1)
            keys.append(key[ok])
            j0s.append(j0[ok])
            ws.append(np.full(ok.sum(), w))
            ds.append(np.full(ok.sum(), d))
    key, j0, w, d = (np.concatenate(v) for v in (keys, j0s, ws, ds))
    j1 = j0 + w
    # the entries that change: from lo to hi - 1
    lo = np.where(d > 0, sw[j0], sw[j0] + d)
    hi = np.where(d > 0, sw[j1 - 1] + d, sw[j1 - 1])
    t0, fits = _starts(problem, lo, hi - 1, W)
    order = np.flatnonzero(fits)[np.argsort(key[fits], kind="stable")]
    t0, j0, j1, d = t0[order], j0[order], j1[order], d[order]
    # each window's entries: the region of entry t is path[#{switches <= t}], and shifting
    # the block j0..j1-1 by d changes that count by #{j in block: sw_j <= t - d} - #{j in
    # block: sw_j <= t}
    t = t0[:, None] + np.arange(n_win)[None]
    count = np.searchsorted(sw, t, side="right")
    moved = np.searchsorted(sw, t - d[:, None], side="right")
    lo_j, hi_j = j0[:, None], j1[:, None]
    count += np.clip(moved, lo_j, hi_j) - np.clip(count, lo_j, hi_j)
    return list(zip(t0.tolist(), path[count]))


class WindowSearch:
    """The windows of one problem's long route: ``solver`` a :class:`jaxlns.qp.ipm.
    BoxSolver` (compiled for :data:`WINDOW` waypoints by :func:`jaxlns.qp.ipm.ready`).
    ``qps`` counts the window QPs solved."""

    def __init__(self, problem: Problem, solver, W: int = WINDOW):
        self.p, self.solver, self.W = problem, solver, int(W)
        self.qps = 0
        self._cache: dict[tuple[int, bytes], float] = {}  # (t0, window's regions) -> gain
        self._base: np.ndarray | None = None  # the base (x, u) the cache's answers are of

    def improving(self, x: np.ndarray, u: np.ndarray, moves, stop=lambda: False,
                  batches: int = SWEEP_BATCHES) -> list[Move]:
        """The improving moves among ``moves`` (``[(t0, the window's entries)]``,
        :func:`shift_windows`, :func:`assignment_windows`) of the base trajectory ``x``,
        ``u``: those whose window's answer is not known, solved in batches while ``stop()``
        is False (the first batch always), until one of ``batches`` batches has found one;
        best gain first."""
        W = self.W
        self._moved_to(np.concatenate([x, u], axis=1))
        e = energy(self.p, u)
        todo, seen = [], set()
        for t0, regs in moves:
            key = (int(t0), np.asarray(regs, np.int16).tobytes())
            if key in seen or key in self._cache:
                continue
            seen.add(key)
            todo.append((key, int(t0), regs))
        out = []
        B = self.solver.batch
        for i in range(0, len(todo), B):
            if i and (stop() or (out and i >= batches * B)):
                break
            part = todo[i : i + B]
            t0s = np.array([t0 for _, t0, _ in part])
            ends = t0s + W - 1
            res = self.solver.solve_windows(np.array([r for _, _, r in part]),
                                            np.c_[x[t0s], u[t0s]], np.c_[x[ends], u[ends]])
            self.qps += len(part)
            for j, (key, t0, regs) in enumerate(part):
                base_e = float(e[t0 : t0 + W].sum())
                gain = base_e - float(res.objective[j]) if res.feasible[j] else -np.inf
                self._cache[key] = gain
                if gain > 1e-9 * (1.0 + base_e):
                    out.append(Move(gain, t0, np.asarray(regs), res.x[j], res.u[j]))
        return sorted(out, key=lambda m: -m.gain)

    def _moved_to(self, y: np.ndarray) -> None:
        """Forget the answers of the windows in which the base trajectory ``y`` (T, ny) is not
        the one they were solved on (a composed move, another base candidate)."""
        old, self._base = self._base, y.copy()
        if old is None or old.shape != y.shape:
            self._cache.clear()
            return
        tol = BASE_TOL * (1.0 + float(np.max(np.abs(y))))
        moved = np.max(np.abs(y - old), axis=1) > tol
        if not moved.any():
            return
        cum = np.r_[0, np.cumsum(moved)]
        W = self.W
        self._cache = {k: g for k, g in self._cache.items() if cum[k[0] + W] == cum[k[0]]}


def compose(problem: Problem, base: np.ndarray, x: np.ndarray, u: np.ndarray,
            moves: list[Move], valid=lambda a: True, W: int = WINDOW):
    """The improving ``moves`` (best first) applied together where their windows do not
    overlap (sharing an end waypoint is allowed: it is held by both) and ``valid`` accepts
    the assignment so far: ``(regions, x, u, the moves taken)``. The windows' interiors
    replace the base's; their end waypoints keep the base's values."""
    n_win = entries(problem, W)
    a, x, u = base.copy(), x.copy(), u.copy()
    taken: list[Move] = []
    for m in moves:
        if any(abs(m.t0 - t.t0) < W - 1 for t in taken):
            continue
        trial = a.copy()
        trial[m.t0 : m.t0 + n_win] = m.regions
        if not valid(trial):
            continue
        a = trial
        inner = slice(m.t0 + 1, m.t0 + W - 1)
        x[inner], u[inner] = m.x[1:-1], m.u[1:-1]
        taken.append(m)
    return a, x, u, taken
