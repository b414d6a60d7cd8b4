"""The application on top of the packages: the `mimir` command, the session runner, env composition
and the benchmarks. Everything may be imported from here; nothing below imports it."""

import os

# numpy's BLAS on one thread a process, as torch's (agent.train): mimir's processes (the learner, its
# rollout workers) share the cores and its matrices are small, so a second BLAS thread only fights
# them (the learner's update: 1.6 ms on one thread, 6-22 ms on two beside another process, 2026-12-17).
# OpenBLAS reads this once, when numpy loads: here, before anything imports numpy.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
