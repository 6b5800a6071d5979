"""XLA's CPU thread settings for the batched QP (issue 32, layout and threading): the same batch
(bench/qp_batch.py's assignments, average family, seed 0) solved in a fresh process per
setting, the settings alternated over ``--rounds`` so that the shared machine's drift falls on
all of them:

* ``default``: one CPU device, XLA's own thread pool;
* ``no-eigen-threads``: ``--xla_cpu_multi_thread_eigen=false``;
* ``two-devices``: ``--xla_force_host_platform_device_count=2``, the batch sharded over both
  (``BatchOptions.shard``, the default);
* ``two-devices-no-eigen-threads``: both flags.

Each process compiles once, then reports the fastest of 3 timed calls of
``solve_fixed_batch``. Writes ``bench/results/qp_threads.json``.

    python bench/qp_threads.py [--T 200] [--B 4096] [--rounds 2]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

OUT = Path(__file__).parent / "results"
SETTINGS = {
    "default": "",
    "no-eigen-threads": "--xla_cpu_multi_thread_eigen=false",
    "two-devices": "--xla_force_host_platform_device_count=2",
    "two-devices-no-eigen-threads": "--xla_force_host_platform_device_count=2 "
                                    "--xla_cpu_multi_thread_eigen=false",
}
CHILD = """
import json, sys, time
import jax, numpy as np
sys.path.insert(0, {bench!r})
from qp_batch import assignments
from jaxlns import envs
from jaxlns.qp.batched import solve_fixed_batch
p = envs.generate("average", seed=0, T={T})
r = assignments(p, {B}, np.random.default_rng(0))
t = time.perf_counter(); solve_fixed_batch(p, r); c = time.perf_counter() - t
ts = []
for _ in range(3):
    t = time.perf_counter(); res = solve_fixed_batch(p, r); ts.append(time.perf_counter() - t)
print(json.dumps({{"devices": len(jax.devices()), "compile_s": c, "times_s": ts,
                  "qps": {B} / min(ts), "feasible": int(res.feasible.sum())}}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--T", type=int, default=200)
    ap.add_argument("--B", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    code = CHILD.format(bench=str(Path(__file__).parent), T=a.T, B=a.B)
    runs = []
    for k in range(a.rounds):
        for name, flags in SETTINGS.items():
            env = dict(os.environ, XLA_FLAGS=flags)
            out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                 text=True, check=True).stdout.strip().splitlines()[-1]
            row = dict(json.loads(out), setting=name, flags=flags, round=k)
            runs.append(row)
            print(f"{name:30s} {row['qps']:7.0f} QP/s (best of {row['times_s']})", flush=True)
    doc = {"command": f"python bench/qp_threads.py --T {a.T} --B {a.B} --rounds {a.rounds}",
           "date": datetime.date.today().isoformat(), "platform": platform.platform(),
           "cpus": os.cpu_count(), "runs": runs}
    (OUT / "qp_threads.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"-> {OUT / 'qp_threads.json'}")


if __name__ == "__main__":
    main()
