"""``jaxlns.compile``: compile, before any timing matters, what the methods run on a shape.

Each method that runs on the batched solver has its own warm-up, which compiles the shapes it
uses (:func:`jaxlns.lns.batched.warm_up`, :func:`jaxlns.rl.policy.warm_up`); this entry point
asks each in turn. ``jaxlns compile`` is the command's twin.
"""

from __future__ import annotations

import time

from jaxlns.lns import batched
from jaxlns.problem import Problem
from jaxlns.rl import policy as policy_method


def compile_problem(problem: Problem, policy=None, timeout: float = 1800.0) -> dict:
    """Compile, in this process, every shape that batched-lns and the policy method run on
    ``problem``'s shape: batched-lns's batch and every batch of a map policy's fast path; with
    ``policy`` (a checkpoint's path or a loaded policy), the policy's own compilations too.
    Returns ``{"batches": [...], "seconds": s}``; a later search of this shape compiles
    nothing (:func:`jaxlns.qp.compiled.ready` is set at once)."""
    t0 = time.perf_counter()
    batches = set(batched.warm_up(problem, timeout))
    batches |= set(policy_method.warm_up(problem, policy, timeout))
    return {"batches": sorted(batches), "seconds": time.perf_counter() - t0}
