"""jaxlns: trajectory planning through unions of convex safe regions (SPEC.md §5).

    import jaxlns
    problem = jaxlns.load_problem("p.json")          # or jaxlns.generate("average", seed=3)
    plan = jaxlns.solve(problem, method="batched-lns", time_limit=10.0)
    batch = jaxlns.solve_fixed_batch(problem, regions)   # (B, n_assign) int
    jaxlns.compile(problem)   # every shape batched-lns and the policy method run, ahead

The JAX parts (``solve_fixed_batch``) are imported on first use, so that host-only work
(loading, checking, the MIQP in its child process) does not pay for importing JAX.
"""

import importlib

from jaxlns.plan import Plan, check_plan, load_plan
from jaxlns.problem import Problem, ProblemError, load_problem, make_problem, save_problem
from jaxlns.solve import METHODS, solve

__version__ = "0.1.0"

__all__ = [
    "METHODS",
    "Plan",
    "Problem",
    "ProblemError",
    "check_plan",
    "compile",
    "generate",
    "load_plan",
    "load_problem",
    "make_problem",
    "save_problem",
    "solve",
    "solve_fixed_batch",
]

# lazy, beside the public names (STYLE: nothing else here): `import jaxlns` takes 0.5 s, with
# the batched solver (JAX) 2.6-3.4 s on 2 loaded CPU cores
_LAZY = {
    "solve_fixed_batch": ("jaxlns.qp.batched", "solve_fixed_batch"),
    "generate": ("jaxlns.envs", "generate"),
    "compile": ("jaxlns.warmup", "compile_problem"),
}


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxlns' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
