"""Methods for tests/test_batch.py only, registered on import. A batch sends the workers the
module of each method registered outside jaxlns, so these run in the pool's and Ray's workers.

Each solves like ``qp`` once its test-only behaviour is over: ``test-crash-once`` kills its
own worker process (SIGKILL, as the kernel's out-of-memory killer would) the first time it
runs on a problem (a marker file per problem in ``options["markers"]`` remembers), ``test-crash``
every time until ``markers/<label>.stop`` exists (``markers/<label>.runs``: the process id of
each run); ``test-sleep`` writes its process id to ``markers/<label>.pid`` and sleeps
``options["seconds"]``; ``test-interrupt`` raises KeyboardInterrupt as Ctrl-C would.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from jaxlns.solve import SolveRequest, _resolve, register


def _qp(problem, req):
    return _resolve("qp")(problem, SolveRequest(req.time_limit, req.seed, req.regions))


def _marker(problem, req, suffix: str) -> Path:
    d = Path(req.options["markers"])
    d.mkdir(exist_ok=True)
    return d / f"{problem.label()}{suffix}"


@register("test-crash-once")
def crash_once(problem, req):
    try:
        fd = os.open(_marker(problem, req, ".crashed"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return _qp(problem, req)
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


@register("test-crash")
def crash(problem, req):
    with open(_marker(problem, req, ".runs"), "a") as f:
        f.write(f"{os.getpid()}\n")
    if _marker(problem, req, ".stop").exists():
        return _qp(problem, req)
    os.kill(os.getpid(), signal.SIGKILL)


@register("test-sleep")
def sleep(problem, req):
    _marker(problem, req, ".pid").write_text(str(os.getpid()))
    time.sleep(float(req.options.get("seconds", 60)))
    return _qp(problem, req)


@register("test-interrupt")
def interrupt(problem, req):
    raise KeyboardInterrupt


crash_once.options = crash.options = frozenset({"markers"})
sleep.options = frozenset({"markers", "seconds"})
interrupt.options = frozenset()
