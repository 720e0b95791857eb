"""Reproduce the paper (arXiv 2506.06459): its controllers on its trips, its figures, its claims.

The orchestration behind ``sleepcruise repro`` and the ``paper_repro/`` scripts
(docs/architecture.md: toolkit sits above controllers and analysis and wires them), one
module per stage of the work:

* :mod:`~toolkit.repro.options` — :class:`ReproOptions` (where, at what scale, on which map:
  CARLA Town07 or the generated maps, labels and folder suffixes from ``envs.map_kinds``),
  :class:`Fig3Options` and :func:`scale` (the protocol's held-out ``test`` trips, the tuning
  trips, the env);
* :mod:`~toolkit.repro.lineup` — who is compared: the paper's baselines (Actn2, Actn8, Rand),
  the tuned constant baseline (``BestFixed<k>``: the fixed level with the best mean reward on
  the ``train`` split, :func:`toolkit.protocol.tune_fixed_level`), every registered optional
  family (MPCs), the trained agents and the clairvoyant bound;
* :mod:`~toolkit.repro.training` — PPO training, called in exactly one place
  (:func:`~toolkit.repro.training.train_agent`), in parallel jobs, or the shipped agents
  reused instead;
* :mod:`~toolkit.repro.fig3` — Fig. 3: train (or reuse) agents per network and seed, judge
  convergence with :mod:`analysis.convergence`;
* :mod:`~toolkit.repro.protocols` — the agent protocols: ``generalisation`` (one model per
  network on the ``train`` split's settings × seeds, tested on the held-out ``test``
  settings; it joins the main table, labels ``LSTM-gen``/``TF-gen``) and ``paper`` (one model
  per network and setting, tested on other trips of that setting; ``protocol_paper.csv``,
  labels ``LSTM-s<k>``/``TF-s<k>``);
* :mod:`~toolkit.repro.results` — the main results table, through
  :func:`toolkit.runner.run_comparison` (which resumes from disk), built once per run;
* :mod:`~toolkit.repro.figures` — Figs. 2, 4, 5, 6, the route map and trip time series;
* :mod:`~toolkit.repro.regret` — every controller's regret against the bound;
* :mod:`~toolkit.repro.tables` — a protocol's printed table and ``timing.json``;
* :mod:`~toolkit.repro.budget` — the opt-in ``budget`` stage (issue: RL against MPC on equal
  terms): every family tuned with the same CPU hours on ``validation``, the winners retrained
  over training seeds 0–2, RL over the tuned OSQP MPC, all driven on the held-out ``test``
  trips; :mod:`~toolkit.repro.budget_rows` its rows and where their trips come from (the
  main run's untuned agents and the bound driven, or taken from the main run's shipped
  bundle), :mod:`analysis.budget_verdict` its verdict table (RL − MPC, paired, Holm) and
  :mod:`~toolkit.repro.budget_curves` the families' tuning curves on one axis
  (docs/tuning.md);
* :mod:`~toolkit.repro.stages` — the stage runner: stage names, the checks before any work,
  the training up front, the stages in order, the paper's §V-B claims printed
  (:func:`analysis.claims.print_claims`).

Outputs go to ``<out>/quick/`` or ``<out>/full/`` (results, ``figures/``, ``fig3_*``).
"""
