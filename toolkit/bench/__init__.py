"""The benchmarks behind ``sleepcruise bench``: performance claims live here, not in unit
tests (docs/architecture.md#performance-intent). Each returns one JSON-able dict.

* :mod:`~toolkit.bench.sim` — simulation speed, env step and reset times (``bench sim``);
* :mod:`~toolkit.bench.mpc` — the MPCs in closed loop on default trips (``bench mpc``);
* :mod:`~toolkit.bench.mpc_replay` — OSQP vs CasADi on recorded step contexts (``bench mpc``,
  ``--replay``);
* :mod:`~toolkit.bench.oracle` — seconds per trip of the clairvoyant bound and its
  convergence (``bench oracle``);
* :mod:`~toolkit.bench.train` — PPO training speed per policy (``bench train``);
* :mod:`~toolkit.bench.machine` — what a result records about the machine.
"""
