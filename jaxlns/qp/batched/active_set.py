"""The dual active-set method (Goldfarb-Idnani) on the Green's function of the base LQ
problem: its state (:class:`DualState`), the exact trajectory of the multipliers
(:func:`dual_trajectory`), the search for violated constraints (:func:`search`), one iteration
without a trajectory (:func:`_gi_step`), and the cheap iterations of a round on the smallest
slot tier that fits (:func:`_inner`, :func:`active_set_round`)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxlns.qp.batched.data import SolverData, SolverStatic, n_y
from jaxlns.qp.batched.lq import base_pass
from jaxlns.qp.batched.ops import argmax0, lincomb, pin, window_max
from jaxlns.qp.batched.regions import RegionFacets, facet_values


class DualState(NamedTuple):
    """State of the dual active-set method (Goldfarb-Idnani), k slots per sequence, batch last.

    A constraint is ``sum_j c_j y[i_j] <= d`` on ``y`` (T*ny) flattened t-major, with one term
    per position axis (``idx``, ``coef``: d arrays each; a facet reads the d coordinates of
    one point, a box its one component with the other coefficients 0); its index ``sel``
    numbers the facets first (entry, point, facet), then the boxes (time, upper/lower, bounded
    component). ``cand`` holds the entering candidates of the last search (one per time
    window, most violated first) that the cheap iterations take in turn."""

    asg: jnp.ndarray  # (n_assign, B) int: the region of every entry
    sel: jnp.ndarray  # (k, B) constraint in each slot
    idx: tuple[jnp.ndarray, ...]  # d of (k, B): the components i_j of each term
    coef: tuple[jnp.ndarray, ...]  # d of (k, B): the coefficients c_j
    d: jnp.ndarray
    on: jnp.ndarray  # (k, B) slot in use (tight, or the pending one)
    pend: jnp.ndarray  # (k, B) the constraint being added (at most one)
    lam: jnp.ndarray  # (k, B) multipliers, >= 0
    H: jnp.ndarray  # (k, k, B) inverse of S_JJ = C_J Gpos C_J' on the tight slots, else 0
    Sp: jnp.ndarray  # (k, B) C_slots Gpos c_p' of the pending constraint p (its own slot: S_pp)
    gp: jnp.ndarray  # (B,) value c_p y - d_p of the pending constraint at the current point
    tol: jnp.ndarray  # (B,) violation tolerance (from the last search)
    cand: jnp.ndarray  # (W, B) candidate constraints of the last search
    cval: jnp.ndarray  # (W, B) their values then; -inf: none, or already tried
    done: jnp.ndarray  # (B,) no violated constraint left (optimal)
    full: jnp.ndarray  # (B,) stopped without an optimum (out of slots, or infeasible)
    bad: jnp.ndarray  # (B,) proved infeasible (pre-screen or the dual step)
    steps: jnp.ndarray  # (B,) iterations used


class FinalState(NamedTuple):
    """What the final check needs of the dual state (the forces and the flags)."""

    asg: jnp.ndarray
    idx: tuple[jnp.ndarray, ...]
    coef: tuple[jnp.ndarray, ...]
    d: jnp.ndarray
    lam: jnp.ndarray
    done: jnp.ndarray
    full: jnp.ndarray
    steps: jnp.ndarray


def final_state(s: DualState) -> FinalState:
    return FinalState(*(getattr(s, f) for f in FinalState._fields))


def dual_trajectory(data: SolverData, st: SolverStatic, s: DualState | FinalState):
    """x (T, nx, B), u (T, nu, B) of the multipliers: one exact linear pass with the forces
    ``C_J' lam`` (so no error accumulates in the primal iterate)."""
    T, ny = st.T, n_y(st)
    nb = s.lam.shape[-1]
    cols = jnp.arange(nb)[None, :]
    f = jnp.zeros((T * ny, nb), s.lam.dtype)
    for i, c in zip(s.idx, s.coef):
        f = f.at[i, cols].add(c * s.lam)
    return base_pass(data.base, f.reshape(T, ny, nb), horizon(data, st))


def horizon(data: SolverData, st: SolverStatic):
    """The problem's own horizon where the solver runs padded steps past it
    (``opts.buckets``, a traced int), else None (static: ``st.T``)."""
    return data.n_steps if st.opts.buckets else None


def _values(data: SolverData, st: SolverStatic, reg: RegionFacets, s: DualState, x, y):
    """Values ``c y - d`` of every constraint that may enter the set: facets (n_f, B), boxes
    (n_b, B), both time-major; -inf at the fixed end points, for absent bounds and for the
    slots in use. ``reg``: the facets of ``s.asg`` (gathered once per loop, not per search)."""
    T, nx = st.T, st.nx
    nb = x.shape[-1]
    vf = facet_values(st, reg, x)  # (n, P, m, B)
    n, P = vf.shape[:2]
    t_pt = np.arange(n)[:, None] + (np.arange(P)[None, :] if P == 2 else 0)
    h = horizon(data, st)
    last = T - 1 if h is None else h - 1  # the fixed end point (padded steps: none free)
    free = (t_pt > 0) & (t_pt < last)
    vf = jnp.where(free[:, :, None, None], vf, -jnp.inf).reshape(-1, nb)
    bc = np.array(st.box, int)  # bounded components (static)
    if st.box:
        lim = jnp.stack([data.hi[bc], -data.lo[bc]])  # (2, nbc)
        ts = np.arange(T)[:, None]
        fixed = ((ts == 0) | (ts == last)) & (bc < nx)[None]
        if h is not None:  # the padded steps: held at (xf, 0), no constraint
            fixed = fixed | (ts > last)
        yb = y[:, bc]  # (T, nbc, B)
        vb = jnp.stack([yb, -yb], axis=1) - lim[None, :, :, None]  # (T, 2, nbc, B)
        vb = jnp.where(fixed[:, None, :, None], -jnp.inf, vb).reshape(-1, nb)
    else:  # no bounds: one never-violated dummy row
        vb = jnp.full((1, nb), -jnp.inf, x.dtype)
    # the slots in use: a scatter into a small mask (the values themselves stay fused into
    # the reductions that read them)
    n_f = vf.shape[0]
    cols = jnp.arange(nb)[None, :]
    used = jnp.zeros((n_f + vb.shape[0], nb), bool).at[jnp.where(s.on, s.sel, n_f + vb.shape[0]),
                                                        cols].set(True, mode="drop")
    vf = jnp.where(used[:n_f], -jnp.inf, vf)
    vb = jnp.where(used[n_f:], -jnp.inf, vb)
    return vf, vb


def _n_facet_rows(data: SolverData, st: SolverStatic) -> int:
    return (st.T - 1 if st.n_pts == 2 else st.T) * st.n_pts * data.pa.facets_b.shape[1]


def _coefficients(data: SolverData, st: SolverStatic, asg: jnp.ndarray, q: jnp.ndarray, n_f: int):
    """``(i_0, …, i_{d-1}, c_0, …, c_{d-1}, d)`` of constraint ``q`` (B,) int, from the
    structure: one flat tuple (its arrays are pinned one by one)."""
    T, ny = st.T, n_y(st)
    m = data.pa.facets_b.shape[1]
    K = data.pa.facets_A.shape[-1]
    P = st.n_pts
    cols = jnp.arange(q.shape[0])
    qf = jnp.clip(q, 0, n_f - 1)
    e, pt, f = qf // (P * m), (qf // m) % P, qf % m
    t = e + pt if P == 2 else e
    r = asg[e, cols]
    cfs = [data.pa.facets_A[r, f, j] for j in range(K)]
    df = data.pa.facets_b[r, f]
    bc = np.array(st.box or (0,), int)
    nbc = len(bc)
    qb = jnp.clip(q - n_f, 0, T * 2 * nbc - 1)
    tb, side, cb = qb // (2 * nbc), (qb // nbc) % 2, qb % nbc
    ib = tb * ny + jnp.asarray(bc)[cb]
    db = jnp.stack([data.hi[bc], -data.lo[bc]])[side, cb]  # (never used without bounds)
    is_f = q < n_f
    idx = tuple(jnp.where(is_f, t * ny + j if j else t * ny, ib).astype(jnp.int32)
                for j in range(K))
    coef = tuple(jnp.where(is_f, cf, 1.0 - 2.0 * side if j == 0 else 0.0)
                 for j, cf in enumerate(cfs))
    d = jnp.where(is_f, df, db)
    return (*idx, *coef, d)


def _schur_col(G: jnp.ndarray, idx, coef, p):
    """``C_slots Gpos c_p'``: (k, B) for the slots' terms ``idx``, ``coef`` (d of (k, B)) and
    constraint ``p = (idx_p, coef_p)`` (d of (B,) each)."""
    n = G.shape[0]
    Gf = G.reshape(-1)
    ia, ca = p
    return lincomb((c, lincomb((b, Gf[i * n + a]) for a, b in zip(ia, ca)))
                for i, c in zip(idx, coef))


def search(data: SolverData, st: SolverStatic, reg: RegionFacets, s: DualState) -> DualState:
    """The exact point of the multipliers and the violated constraints: sequences with nothing
    violated (and nothing pending) are optimal; the others get the most violated constraint of
    each time window as candidates, most violated first; the pending value is refreshed."""
    nb = s.lam.shape[-1]
    W = s.cand.shape[0]
    x, u = dual_trajectory(data, st, s)
    y = jnp.concatenate([x, u], axis=1)  # (T, ny, B)
    yf = y.reshape(-1, nb)
    cols = jnp.arange(nb)
    vf, vb = _values(data, st, reg, s, x, y)
    n_f = vf.shape[0]
    tol = 1e-8 * (1.0 + jnp.max(jnp.abs(x), axis=(0, 1)))
    live = ~s.done & ~s.full
    has_pend = jnp.any(s.pend, axis=0)
    (mf, jf), (mb, jb) = window_max(vf, W), window_max(vb, W)
    val = jnp.maximum(mf, mb)
    ids = jnp.where(mb > mf, n_f + jb, jf).astype(jnp.int32)
    cval = jnp.where(val > tol[None], val, -jnp.inf)
    gmax = jnp.max(val, axis=0)
    opt = live & ~has_pend & (gmax <= tol)
    pi = jnp.argmax(s.pend, axis=0)
    gp = (lincomb((c[pi, cols], yf[i[pi, cols], cols]) for i, c in zip(s.idx, s.coef))
          - s.d[pi, cols])
    return s._replace(done=s.done | opt, tol=tol, cand=ids, cval=cval,
                      gp=jnp.where(has_pend, gp, s.gp))


def _gi_step(data: SolverData, st: SolverStatic, s: DualState) -> DualState:
    """One Goldfarb-Idnani iteration of every live sequence, without a trajectory.

    Without a pending constraint, the next candidate ``p`` of the last search enters
    (multiplier 0) if it is still violated: its value ``c_p y - d_p = c_p y* - d_p - S_p' lam``
    comes from its Schur column ``S_p = C Gpos c_p'``. Its multiplier then rises while the tight
    set stays tight (direction ``dl = -H S_Jp``); a tight multiplier reaching 0 first is dropped
    (partial step, ``p`` stays pending), otherwise ``p`` becomes tight (full step). ``H =
    S_JJ^-1`` is kept by rank-one updates: the bordered inverse when ``p`` is added, the
    principal-submatrix inverse when ``j`` is dropped. Any violated constraint may enter (the
    dual objective still rises), so candidates need not be the most violated ones."""
    k, nb = s.lam.shape
    W = s.cand.shape[0]
    cols = jnp.arange(nb)
    n_f = _n_facet_rows(data, st)
    live = ~s.done & ~s.full
    has_pend = jnp.any(s.pend, axis=0)
    cv, ci = argmax0(s.cval)  # the most violated untried candidate (at the last search)
    q = s.cand[ci, cols]
    want = live & ~has_pend & (cv > -jnp.inf)
    free = ~s.on
    full = s.full | (want & ~jnp.any(free, axis=0))
    want = want & ~full
    slot = jnp.argmax(free, axis=0)
    K = len(s.idx)
    cq = _coefficients(data, st, s.asg, q, n_f)
    q, want, full, slot, *cq = pin(q, want, full, slot, *cq)
    ia, ca, dq = tuple(cq[:K]), tuple(cq[K:2 * K]), cq[2 * K]
    S_c = _schur_col(data.Gpos, s.idx, s.coef, (ia, ca))  # (k, B)
    S_cc = _schur_col(data.Gpos, ia, ca, (ia, ca))
    vs = data.vstar
    g_c = (lincomb((b, vs[a]) for a, b in zip(ia, ca)) - dq
           - jnp.sum(jnp.where(s.on, S_c * s.lam, 0.0), axis=0))
    accept = pin(want & (g_c > s.tol))
    cval = jnp.where((jnp.arange(W)[:, None] == ci[None]) & want[None], -jnp.inf, s.cval)
    onehot = (jnp.arange(k)[:, None] == slot[None]) & accept[None]
    sel = jnp.where(onehot, q[None], s.sel)
    terms = [jnp.where(onehot, a[None], b) for a, b in zip(cq, (*s.idx, *s.coef, s.d))]
    slot_idx, slot_coef, d = tuple(terms[:K]), tuple(terms[K:2 * K]), terms[2 * K]
    on = s.on | onehot
    pend = s.pend | onehot
    lam = jnp.where(onehot, 0.0, s.lam)
    Sp = jnp.where(accept[None], jnp.where(onehot, S_cc[None], S_c), s.Sp)
    g_p = jnp.where(accept, g_c, s.gp)
    active = live & (has_pend | accept) & ~full
    tol = s.tol
    # the dual step along the pending constraint p
    pi = jnp.argmax(pend, axis=0)
    S_pp = Sp[pi, cols]
    J = on & ~pend
    S_Jp = jnp.where(J, Sp, 0.0)
    # a reduce, not an unrolled sum: XLA would fuse that into the k^2 H update (k times over)
    dl = jnp.where(J, -jnp.sum(s.H * S_Jp[None], axis=1), 0.0)
    s_pp = S_pp + jnp.sum(S_Jp * dl, axis=0)
    t_f = jnp.maximum(g_p, 0.0) / jnp.maximum(s_pp, 1e-300)
    ratio = jnp.where(J & (dl < 0), lam / jnp.where(dl < 0, -dl, 1.0), jnp.inf)
    t_p = jnp.min(ratio, axis=0)
    j_blk = jnp.argmin(ratio, axis=0)
    # p is (numerically) a combination of the tight set and nothing can be dropped: the
    # constraints are inconsistent, the QP is infeasible (Goldfarb-Idnani's exit)
    infeas = active & (s_pp <= 1e-9 * S_pp) & ~jnp.isfinite(t_p) & (g_p > tol)
    bad = s.bad | infeas
    active = active & ~infeas
    t = jnp.minimum(t_f, t_p)
    full_step = t_f <= t_p
    t, full_step, active, bad = pin(t, full_step, active, bad)
    pf = pend.astype(lam.dtype)
    lam_n = jnp.maximum(lam + t[None] * (dl + pf), 0.0)
    drop = (jnp.arange(k)[:, None] == j_blk[None]) & (active & ~full_step)[None]
    lam_n = jnp.where(drop, 0.0, lam_n)
    a = active[None]
    lam_n = jnp.where(a, lam_n, lam)
    g_p = g_p - jnp.sum(Sp * (lam_n - lam), axis=0)
    # H update: + w w'/s_pp (p becomes tight) or - h_j h_j'/H_jj (j dropped), one rank-one form
    h_j = jnp.take_along_axis(s.H, j_blk[None, None, :], axis=1)[:, 0]  # (k, B)
    H_jj = h_j[j_blk, cols]
    w = jnp.where(full_step[None], dl + pf, h_j)
    coef = jnp.where(full_step, 1.0 / jnp.maximum(s_pp, 1e-300),
                     -1.0 / jnp.where(H_jj != 0, H_jj, 1.0))
    coef = jnp.where(active, coef, 0.0)
    w, coef, drop = pin(w, coef, drop)
    H = s.H + coef[None, None] * w[:, None] * w[None, :]
    H = jnp.where(drop[:, None] | drop[None, :], 0.0, H)
    pend_n = pend & ~(full_step & active)[None]
    return DualState(
        asg=s.asg, sel=sel, idx=slot_idx, coef=slot_coef, d=d,
        on=jnp.where(a, on & ~drop, on), pend=jnp.where(a, pend_n, pend),
        lam=lam_n, H=H, Sp=Sp, gp=g_p, tol=tol, cand=s.cand, cval=cval,
        done=s.done, full=full | bad, bad=bad, steps=s.steps + active,
    )


_SLOTTED = ("sel", "idx", "coef", "d", "on", "pend", "lam", "Sp")


#: blocks narrower than this run their cheap iterations on all slots (the tiers' extra
#: compilation pays off only where the k^2 updates are wide)
_TIER_LANES = 256


def slot_tiers(k: int) -> tuple[int, ...]:
    """Slot counts the cheap iterations may run on: thirds of ``k`` (``k`` itself last)."""
    return tuple(sorted({t for t in (k // 3, (2 * k) // 3) if t >= 8} | {k}))


def _inner(data: SolverData, st: SolverStatic, s: DualState) -> DualState:
    """``st.opts.inner`` cheap iterations on the first ``t`` slots only, for the smallest tier
    ``t`` that no sequence of the block can outgrow in them: a new constraint takes the lowest
    free slot, so ``inner`` steps after the round starts every used slot is below ``t`` when
    the highest used one is below ``t - inner``. The rank-one updates of H then cost
    ``t^2``, not ``k^2`` (most sequences hold a handful of constraints)."""
    k = s.lam.shape[0]
    n = st.opts.inner

    def steps(s):
        return lax.fori_loop(0, n, lambda _, s: _gi_step(data, st, s), s)

    tiers = slot_tiers(k)
    if len(tiers) == 1 or s.lam.shape[1] < _TIER_LANES:  # small blocks: not worth compiling
        return steps(s)
    top = jnp.max(jnp.where(s.on, jnp.arange(1, k + 1)[:, None], 0))  # highest used slot + 1

    def on_slots(t):
        def run(s):
            tm = jax.tree_util.tree_map  # the slotted fields: arrays, or tuples of them
            sub = s._replace(H=s.H[:t, :t],
                             **{f: tm(lambda a: a[:t], getattr(s, f)) for f in _SLOTTED})
            out = steps(sub)
            return out._replace(H=s.H.at[:t, :t].set(out.H),
                                **{f: tm(lambda a, b: a.at[:t].set(b), getattr(s, f),
                                         getattr(out, f)) for f in _SLOTTED})
        return run

    branches = [on_slots(t) for t in tiers[:-1]] + [steps]
    which = jnp.sum(top + n > jnp.array(tiers[:-1]))
    return lax.switch(which, branches, s)


def active_set_round(data: SolverData, st: SolverStatic, reg: RegionFacets,
                     s: DualState) -> DualState:
    """One search and ``st.opts.inner`` cheap iterations (``reg``: the facets of ``s.asg``)."""
    return _inner(data, st, search(data, st, reg, s))
