"""sleepcruise toolkit: what ties the layers together (it sits above controllers and analysis).

* ``runner`` — the benchmark runner: controllers × traffic settings × trip seeds on identical
  trips, local processes or Ray, results on disk (resumable);
* ``experiment`` — experiment files (TOML/JSON) and run manifests, validated;
* ``protocol`` — the protocol's splits (train, validation, held-out test) and the tuned
  constant baseline;
* ``repro/`` — the paper's reproduction, one module per stage (options, line-up, training,
  Fig. 3, protocols, results, figures, regret, tables, the stage runner);
* ``diagnosis`` — the PPO diagnosis grid (why an agent collapses to one level);
* ``sensitivity`` — the baseline claims with each invented part varied;
* ``show`` — trip videos from saved records;
* ``soak`` — the soak test of the world;
* ``bench/`` — the benchmarks (sim, mpc, mpc_replay, oracle, train);
* ``cli/`` — the ``sleepcruise`` command line, one module per command group.
"""
