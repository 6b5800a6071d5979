"""The planning problem (SPEC §1) and its file format ``jaxlns.problem/1`` (SPEC §2).

A :class:`Problem` is immutable: its arrays are read-only numpy arrays and every field is checked
once, when it is built. ``load_problem`` / ``problem_from_dict`` raise :class:`ProblemError`, a
``ValueError`` whose message names the file and the field, e.g.
``p.json: regions[2].b: has 3 entries, A has 4 rows``.

Dynamics are continuous, ``xdot = A x + B u``, discretised with the trapezoid rule

.. math::  x_{t+1} - x_t = \\tfrac{dt}{2}(A x_{t+1} + B u_{t+1} + A x_t + B u_t),

so the control has ``T`` entries, one per waypoint, like the state. Positions lie in R^d, d = 2
or 3: the problem's dimension is its regions' column count (all regions alike, SPEC §4.1). The
report writes the state as a point of R²; a double integrator needs position *and* velocity, so
the state here is ``x = (p, v)`` of ``2d`` entries by default (any ``nx >= d`` whose first ``d``
entries are the position).

One module beyond 500 lines: the problem and its file format are one contract (docs/spec.md
§1-2), each field's validation beside the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxlns.io import atomic_write_text

FORMAT = "jaxlns.problem/1"
SAFETY_MODES = ("segment", "waypoint")
#: positions of x0/xf may lie this far outside a region and still count as inside it
INSIDE_TOL = 1e-7
#: relative allowance for the rounding of a dual function's evaluation (the bounds' dual values)
EVAL_MARGIN = 1e-9
#: largest magnitude accepted for any number of a problem file
MAX_ABS = 1e8
#: position dimensions a problem may have (its regions' column count)
DIMS = (2, 3)

_KNOWN = (
    "format", "name", "regions", "obstacles", "dynamics", "R", "T", "dt", "x0", "xf",
    "u_max", "v_max", "safety", "family", "seed",
)


class ProblemError(ValueError):
    """A problem file or dict breaks ``jaxlns.problem/1``; the message names file and field."""

    def __init__(self, source: str, field: str, what: str):
        self.source, self.field, self.what = source, field, what
        super().__init__(f"{source}: {field}: {what}" if field else f"{source}: {what}")


@dataclasses.dataclass(frozen=True)
class Region:
    """An H-polytope ``{p in R^d : A p <= b}``; ``A``: (m, d), ``b``: (m,)."""

    A: np.ndarray
    b: np.ndarray

    def contains(self, p: np.ndarray, tol: float = INSIDE_TOL) -> bool:
        return bool(np.all(self.A @ np.asarray(p, float) - self.b <= tol))

    def violation(self, p: np.ndarray) -> np.ndarray:
        """``max_i (A_i p - b_i)`` for points ``p``: (..., d) -> (...)."""
        return np.max(np.asarray(p, float) @ self.A.T - self.b, axis=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """One planning problem of SPEC §1. Build with :func:`problem_from_dict` or
    :func:`make_problem`, which validate; every array is read-only."""

    regions: tuple[Region, ...]
    A: np.ndarray  # (nx, nx) continuous dynamics
    B: np.ndarray  # (nx, nu)
    R: np.ndarray  # (nu, nu) symmetric positive definite
    T: int
    dt: float
    x0: np.ndarray  # (nx,)
    xf: np.ndarray  # (nx,)
    u_max: float | None = None
    v_max: float | None = None
    safety: str = "segment"
    obstacles: tuple[np.ndarray, ...] = ()
    name: str | None = None
    family: str | None = None
    seed: int | None = None
    extra: dict = dataclasses.field(default_factory=dict)  # unknown fields, kept as read
    #: sha256 (hex) of the bytes of the file the problem was read from (:func:`load_problem`);
    #: None for a problem built in memory. Not part of the problem's content (``to_dict``).
    file_sha256: str | None = dataclasses.field(default=None, compare=False)

    # -- sizes -----------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[1]

    @property
    def n_regions(self) -> int:
        return len(self.regions)

    @property
    def dim(self) -> int:
        """The position dimension d (2 or 3): the regions' column count; the state's first
        ``d`` entries are the position."""
        return self.regions[0].A.shape[1]

    @property
    def n_assign(self) -> int:
        """Length of an assignment: T-1 segments ("segment") or T waypoints ("waypoint")."""
        return self.T - 1 if self.safety == "segment" else self.T

    # -- conversions -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        d: dict[str, Any] = {"format": FORMAT}
        if self.name is not None:
            d["name"] = self.name
        d["regions"] = [{"A": r.A.tolist(), "b": r.b.tolist()} for r in self.regions]
        if self.obstacles:
            d["obstacles"] = [o.tolist() for o in self.obstacles]
        d["dynamics"] = {"A": self.A.tolist(), "B": self.B.tolist()}
        d["R"] = self.R.tolist()
        d["T"] = self.T
        d["dt"] = self.dt
        d["x0"] = self.x0.tolist()
        d["xf"] = self.xf.tolist()
        d["u_max"] = self.u_max
        d["v_max"] = self.v_max
        d["safety"] = self.safety
        if self.family is not None:
            d["family"] = self.family
        if self.seed is not None:
            d["seed"] = self.seed
        d.update(self.extra)
        return d

    def to_json(self) -> str:
        """Canonical text: the same problem always gives the same bytes."""
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    def digest(self) -> str:
        """sha256 (hex) of the canonical JSON :meth:`to_json`: the same for equal content
        whatever the file's layout."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def label(self) -> str:
        """What a plan file records in its ``problem`` field (SPEC §3): the name; else the
        sha256 hex digest of the problem file's bytes when the problem was read from a file
        (``sha256sum FILE``); else, for a problem built in memory, :meth:`digest`, the sha256 of
        its canonical JSON, which is the file's sha256 once written by :func:`save_problem`."""
        if self.name:
            return self.name
        return self.file_sha256 if self.file_sha256 else self.digest()

    def replace(self, **changes: Any) -> Problem:
        """A validated copy with some fields changed (``problem.replace(T=100)``)."""
        d = self.to_dict()
        for k, v in changes.items():
            if k in ("A", "B"):
                d["dynamics"][k] = np.asarray(v).tolist()
            elif k == "regions":
                d["regions"] = [
                    {"A": np.asarray(r.A).tolist(), "b": np.asarray(r.b).tolist()} for r in v
                ]
            elif isinstance(v, np.ndarray):
                d[k] = v.tolist()
            else:
                d[k] = v
        return problem_from_dict(d, source=self.name or "<problem>")


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------
def double_integrator(drag: float = 0.1, d: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The default d-dimensional double integrator with drag ``c`` (SPEC §1, §4.1): state
    ``x = (p, v)`` (2d), control ``u`` (d), ``pdot = v``, ``vdot = -c v + u``; returns (A, B).

    For d = 2: ``A = [[0,0,1,0],[0,0,0,1],[0,0,-c,0],[0,0,0,-c]]``, ``B = [[0,0],[0,0],[1,0],
    [0,1]]``. Every zero is +0.0, so the problem's JSON is the same bytes for every d."""
    c = float(drag)
    if d not in DIMS:
        raise ValueError(f"d must be one of {DIMS}, got {d!r}")
    A = np.zeros((2 * d, 2 * d))
    A[:d, d:] = np.eye(d)
    A[d:, d:] = np.diag(np.full(d, -c))
    B = np.zeros((2 * d, d))
    B[d:] = np.eye(d)
    return A, B


def trapezoid_residual(problem: Problem, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Residual of the trapezoid dynamics, (T-1, nx):
    ``x_{t+1} - x_t - dt/2 (A x_{t+1} + B u_{t+1} + A x_t + B u_t)``."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    f = x @ problem.A.T + u @ problem.B.T
    return x[1:] - x[:-1] - 0.5 * problem.dt * (f[1:] + f[:-1])


def discrete_step(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """``(M, N)`` with ``x_{t+1} = M x_t + N (u_t + u_{t+1})``, the trapezoid rule solved for
    ``x_{t+1}``: ``M = (I - hA)^{-1}(I + hA)``, ``N = (I - hA)^{-1} h B``, ``h = dt/2``."""
    h = 0.5 * problem.dt
    eye = np.eye(problem.nx)
    E = eye - h * problem.A
    return np.linalg.solve(E, eye + h * problem.A), np.linalg.solve(E, h * problem.B)


def objective(problem: Problem, u: np.ndarray) -> float:
    """``sum_t u_t^T R u_t`` over all T controls."""
    u = np.asarray(u, float)
    return float(np.einsum("ti,ij,tj->", u, problem.R, u))


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, field: str, what: str):
        raise ProblemError(self.source, field, what)

    def integer(self, v: Any, field: str) -> int:
        """``v`` as an int: an int, or a float with an integral value (``20.0`` is 20)."""
        if isinstance(v, float) and math.isfinite(v) and v.is_integer():
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(field, f"must be an integer, got {_kind(v)}")
        return v

    def number(self, v: Any, field: str, *, positive: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(field, f"must be a number, got {_kind(v)}")
        try:
            v = float(v)
        except OverflowError:  # a JSON integer beyond float range, e.g. 10**400
            self.fail(field, "magnitude exceeds the float range")
        if not math.isfinite(v):
            self.fail(field, f"must be finite, got {v}")
        if abs(v) > MAX_ABS:
            self.fail(field, f"magnitude {v:g} exceeds {MAX_ABS:g}")
        if positive and v <= 0:
            self.fail(field, f"must be > 0, got {v:g}")
        return v

    def vector(self, v: Any, field: str, n: int | None = None) -> np.ndarray:
        if not isinstance(v, list):
            self.fail(field, f"must be a list of numbers, got {_kind(v)}")
        if n is not None and len(v) != n:
            self.fail(field, f"must have {n} entries, got {len(v)}")
        return np.array([self.number(e, f"{field}[{i}]") for i, e in enumerate(v)], float)

    def matrix(self, v: Any, field: str, rows: int | None = None, cols: int | None = None):
        if not isinstance(v, list) or not v:
            self.fail(field, f"must be a non-empty list of rows, got {_kind(v)}")
        if rows is not None and len(v) != rows:
            self.fail(field, f"must have {rows} rows, got {len(v)}")
        if cols is None:
            cols = len(v[0]) if isinstance(v[0], list) else None
        out = [self.vector(r, f"{field}[{i}]", cols) for i, r in enumerate(v)]
        if cols == 0:
            self.fail(field, "rows must not be empty")
        return np.array(out, float).reshape(len(v), cols)


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return f"the number {v!r}"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, float)
    a.setflags(write=False)
    return a


def _box_interior(A: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, bool] | None:
    """:func:`region_interior` in closed form for a box of any orientation: ``2d`` rows, the
    first ``d`` orthonormal directions (after normalising) and the last ``d`` their negatives
    (the layout :func:`box` writes); None for any other polytope (the LPs decide it)."""
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    m, d = A.shape
    if m != 2 * d:
        return None
    norms = np.linalg.norm(A, axis=1)
    if np.any(norms <= 0):
        return None
    N, c = A / norms[:, None], b / norms
    if not np.allclose(N[:d] @ N[:d].T, np.eye(d), atol=1e-12, rtol=0) \
            or not np.allclose(N[d:], -N[:d], atol=1e-12, rtol=0):
        return None
    hi, lo = c[:d], -c[d:]  # lo <= N_k p <= hi along each direction
    radius = float(min(np.min((hi - lo) / 2.0), 1e6))
    centre = N[:d].T @ ((hi + lo) / 2.0)
    return radius, centre, True


def region_interior(A: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray | None, bool]:
    """Chebyshev ball and boundedness of ``{p in R^d : A p <= b}`` by LPs (HiGHS through
    scipy); ``A``: (m, d).

    Returns ``(radius, centre, bounded)``; ``radius <= 0`` means an empty interior."""
    box = _box_interior(A, b)
    if box is not None:
        return box
    from scipy.optimize import linprog

    d = A.shape[1]
    norms = np.linalg.norm(A, axis=1)
    # maximise r  s.t.  A p + r |a_i| <= b,  r <= 1e6 (cap keeps the LP bounded)
    res = linprog(
        c=[0] * d + [-1], A_ub=np.c_[A, norms], b_ub=b,
        bounds=[(None, None)] * d + [(None, 1e6)], method="highs",
    )
    if res.status != 0:
        return -1.0, None, True
    radius, centre = float(res.x[d]), np.array(res.x[:d])
    bounded = True
    for k in range(d):  # +e_k, -e_k: the directions (1,0), (-1,0), (0,1), (0,-1) in 2-D
        for sign in (1, -1):
            c = [0] * d
            c[k] = sign
            r2 = linprog(c=c, A_ub=A, b_ub=b, bounds=[(None, None)] * d, method="highs")
            if r2.status == 3 or (r2.status == 0 and abs(r2.fun) > 10 * MAX_ABS):
                bounded = False
                break
        if not bounded:
            break
    return radius, centre, bounded


def regions_from_list(raw: Any, source: str = "<problem>") -> tuple[Region, ...]:
    """Validate the ``regions`` list of a problem (or map) document: each an object with ``A``
    (m, d) and ``b`` (m,), d = 2 or 3 and alike for all, bounded with a non-empty interior."""
    ck = _Checker(source)
    if not isinstance(raw, list) or not raw:
        ck.fail("regions", f"must be a non-empty list, got {_kind(raw)}")
    regions = []
    dim = None  # the position dimension: regions[0]'s column count, the others alike
    for i, r in enumerate(raw):
        f = f"regions[{i}]"
        if not isinstance(r, dict):
            ck.fail(f, f"must be an object with A and b, got {_kind(r)}")
        Ai = ck.matrix(r.get("A"), f + ".A")
        if dim is None:
            dim = Ai.shape[1]
            if dim not in DIMS:
                ck.fail(f + ".A", f"has {dim} columns; positions are 2-D or 3-D (2 or 3 "
                        "columns)")
        elif Ai.shape[1] != dim:
            ck.fail(f + ".A", f"has {Ai.shape[1]} columns, regions[0] has {dim}")
        bi = ck.vector(r.get("b"), f + ".b")
        if len(bi) != len(Ai):
            ck.fail(f + ".b", f"has {len(bi)} entries, A has {len(Ai)} rows")
        radius, _, bounded = region_interior(Ai, bi)
        if radius <= 1e-9:
            ck.fail(f, "is empty or has no interior")
        if not bounded:
            ck.fail(f, "is unbounded")
        regions.append(Region(_readonly(Ai), _readonly(bi)))
    return tuple(regions)


def problem_from_dict(d: Any, source: str = "<problem>") -> Problem:
    """Validate a parsed ``jaxlns.problem/1`` document and build the :class:`Problem`."""
    ck = _Checker(source)
    if not isinstance(d, dict):
        ck.fail("", f"must be a JSON object, got {_kind(d)}")
    fmt = d.get("format")
    if fmt != FORMAT:
        ck.fail("format", f"must be {FORMAT!r}, got {fmt!r}")

    # dynamics first: nx, nu fix the other shapes
    dyn = d.get("dynamics")
    if not isinstance(dyn, dict):
        ck.fail("dynamics", f"must be an object with A and B, got {_kind(dyn)}")
    A = ck.matrix(dyn.get("A"), "dynamics.A")
    nx = A.shape[0]
    if A.shape != (nx, nx):
        ck.fail("dynamics.A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
    if nx < 2:
        ck.fail("dynamics.A", f"state dimension must be >= 2 (position first), got {nx}")
    B = ck.matrix(dyn.get("B"), "dynamics.B", rows=nx)
    nu = B.shape[1]
    R = ck.matrix(d.get("R"), "R", rows=nu, cols=nu)
    if not np.allclose(R, R.T, rtol=1e-9, atol=1e-12):
        ck.fail("R", "must be symmetric")
    if np.linalg.eigvalsh(R).min() <= 1e-12 * max(1.0, np.abs(R).max()):
        ck.fail("R", "must be positive definite")

    T = ck.integer(d.get("T"), "T")
    if T < 2:
        ck.fail("T", f"must be >= 2, got {T}")
    if T > 100_000:
        ck.fail("T", f"must be <= 100000, got {T}")
    dt = ck.number(d.get("dt"), "dt", positive=True)
    eye = np.eye(nx)
    if abs(np.linalg.det(eye - 0.5 * dt * A)) < 1e-12:
        ck.fail("dt", "I - dt/2·A is singular: the trapezoid step is not defined")

    x0 = ck.vector(d.get("x0"), "x0", nx)
    xf = ck.vector(d.get("xf"), "xf", nx)
    u_max = d.get("u_max")
    u_max = None if u_max is None else ck.number(u_max, "u_max", positive=True)
    v_max = d.get("v_max")
    v_max = None if v_max is None else ck.number(v_max, "v_max", positive=True)
    safety = d.get("safety")
    if safety is None:  # optional: absent or null means the default
        safety = "segment"
    if safety not in SAFETY_MODES:
        ck.fail("safety", f"must be 'segment' or 'waypoint', got {safety!r}")

    regions = list(regions_from_list(d.get("regions"), source))
    dim = regions[0].A.shape[1]

    obstacles = []
    raw_obs = d.get("obstacles", [])
    if raw_obs is None:
        raw_obs = []
    if not isinstance(raw_obs, list):
        ck.fail("obstacles", f"must be a list of polygons, got {_kind(raw_obs)}")
    for i, o in enumerate(raw_obs):
        obstacles.append(_readonly(ck.matrix(o, f"obstacles[{i}]", cols=2)))

    if nx < dim:
        ck.fail("x0", f"has {nx} entries (the state dimension of dynamics.A), fewer than the "
                f"{dim} position coordinates of the regions: the state starts with the position")
    for field, x in (("x0", x0), ("xf", xf)):
        if not any(r.contains(x[:dim]) for r in regions):
            where = ", ".join(f"{v:g}" for v in x[:dim])
            ck.fail(field, f"position ({where}) lies outside every region")
    if v_max is not None:
        for field, x in (("x0", x0), ("xf", xf)):
            if np.any(np.abs(x[dim:]) > v_max + 1e-9):
                ck.fail(field, f"velocity entries exceed v_max = {v_max:g}")

    name = d.get("name")
    if name is not None and not isinstance(name, str):
        ck.fail("name", f"must be a string, got {_kind(name)}")
    family = d.get("family")
    if family is not None and not isinstance(family, str):
        ck.fail("family", f"must be a string, got {_kind(family)}")
    seed = d.get("seed")
    if seed is not None:
        seed = ck.integer(seed, "seed")

    extra = {k: v for k, v in d.items() if k not in _KNOWN}
    for k, v in extra.items():  # kept and written back: must stay plain, finite JSON
        try:
            json.dumps(v, allow_nan=False)
        except (ValueError, TypeError, RecursionError) as e:
            ck.fail(str(k), f"unknown field kept as read must be finite JSON ({e})")

    return Problem(
        regions=tuple(regions), A=_readonly(A), B=_readonly(B), R=_readonly(R), T=T, dt=dt,
        x0=_readonly(x0), xf=_readonly(xf), u_max=u_max, v_max=v_max, safety=safety,
        obstacles=tuple(obstacles), name=name, family=family, seed=seed,
        extra=extra,
    )


def make_problem(
    regions: list,
    x0,
    xf,
    T: int,
    dt: float,
    *,
    A=None,
    B=None,
    R=None,
    u_max: float | None = None,
    v_max: float | None = None,
    safety: str = "segment",
    obstacles: list | None = None,
    name: str | None = None,
    family: str | None = None,
    seed: int | None = None,
    extra: dict | None = None,
) -> Problem:
    """Build a validated problem from Python values. ``regions``: list of ``(A, b)`` pairs or
    :class:`Region`; ``A, B`` default to :func:`double_integrator` in the regions' dimension
    (the first region's column count), ``R`` to the identity; ``extra``: further fields, kept
    as unknown fields are (JSON values)."""
    if A is None or B is None:
        r0 = regions[0] if len(regions) else None
        A0 = r0.A if isinstance(r0, Region) else (r0[0] if r0 is not None else None)
        d = np.shape(A0)[1] if A0 is not None and np.ndim(A0) == 2 else 2
        A, B = double_integrator(d=d if d in DIMS else 2)
    A, B = np.asarray(A, float), np.asarray(B, float)
    R = np.eye(B.shape[1]) if R is None else np.asarray(R, float)
    regs = []
    for r in regions:
        Ai, bi = (r.A, r.b) if isinstance(r, Region) else r
        regs.append({"A": np.asarray(Ai, float).tolist(), "b": np.asarray(bi, float).tolist()})
    d: dict[str, Any] = {"format": FORMAT}
    if name is not None:
        d["name"] = name
    d["regions"] = regs
    if obstacles:
        d["obstacles"] = [np.asarray(o, float).tolist() for o in obstacles]
    d.update(
        dynamics={"A": A.tolist(), "B": B.tolist()}, R=R.tolist(), T=int(T), dt=float(dt),
        x0=np.asarray(x0, float).tolist(), xf=np.asarray(xf, float).tolist(),
        u_max=u_max, v_max=v_max, safety=safety,
    )
    if family is not None:
        d["family"] = family
    if seed is not None:
        d["seed"] = seed
    d.update(extra or {})
    return problem_from_dict(d, source=name or "<problem>")


def box(*bounds: float) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box as ``(A, b)``, rows ``+e_k`` then ``-e_k``: ``box(xmin, ymin, xmax,
    ymax)`` in 2-D, ``box(xmin, ymin, zmin, xmax, ymax, zmax)`` in 3-D."""
    if len(bounds) not in (4, 6):
        raise ValueError(f"box takes 4 (2-D) or 6 (3-D) numbers, got {len(bounds)}")
    d = len(bounds) // 2
    lo, hi = np.array(bounds[:d], float), np.array(bounds[d:], float)
    A = np.vstack([np.eye(d), -np.eye(d) + 0.0])  # + 0.0: no -0.0 entries
    return A, np.concatenate([hi, -lo]) + 0.0


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def read_json(path: str | Path, what: str = "file") -> Any:
    """Parse a JSON file; any failure is a :class:`ProblemError` naming the file."""
    return _read_json_bytes(path, what)[0]


def _read_json_bytes(path: str | Path, what: str = "file") -> tuple[Any, bytes]:
    """:func:`read_json` and the file's bytes."""
    path = str(path)
    try:
        raw = Path(path).read_bytes()
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ProblemError(path, "", f"no such {what}") from None
    except IsADirectoryError:
        raise ProblemError(path, "", f"is a directory, not a {what}") from None
    except UnicodeDecodeError:
        raise ProblemError(path, "", "is not UTF-8 text") from None
    except OSError as e:
        raise ProblemError(path, "", f"cannot be read ({e.strerror})") from None
    except ValueError as e:  # e.g. an embedded NUL byte in the path
        raise ProblemError(path.replace("\0", "\\0"), "", f"cannot be read ({e})") from None
    try:
        return json.loads(text, parse_constant=_reject_constant), raw
    except (ValueError, RecursionError) as e:
        raise ProblemError(path, "", f"is not valid JSON ({e})") from None


def load_problem(path: str | Path) -> Problem:
    """Read and validate a ``jaxlns.problem/1`` file; the problem keeps the sha256 of the
    file's bytes (``file_sha256``), which labels plans of an unnamed problem."""
    d, raw = _read_json_bytes(path, "problem file")
    problem = problem_from_dict(d, source=str(path))
    return dataclasses.replace(problem, file_sha256=hashlib.sha256(raw).hexdigest())


def save_problem(problem: Problem, path: str | Path) -> None:
    """Write the problem's canonical JSON atomically."""

    atomic_write_text(path, problem.to_json())
