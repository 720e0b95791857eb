"""Controller labels of a results table: training seeds, and the roles of the PPO agents.

A learned controller is trained with several training seeds and each seed drives the trips
as its own row label (:func:`seed_label`): seed 0 keeps the agent's label (``LSTM``), seed
k > 0 is ``LSTM.seed<k>``. :func:`pool_training_seeds` turns those rows back into one
agent per label with an integer ``training_seed`` column, the form the three-factor
(setting × trip seed × training seed) bootstrap of :mod:`analysis.stats` reads.

The agents' roles (:data:`AGENT_ROLES`) name which labels the paper's claims test
(:mod:`analysis.claims`): the paper's set-up agents ``LSTM`` and ``TF`` (one model per
network trained on one setting, the paper's protocol, arXiv 2506.06459 §V) and the
generalisation agents ``LSTM-gen`` and ``TF-gen`` (trained across the ``train`` split's
settings, tested on settings they never saw). The labels are the ones the reproduction
gives its agents (``toolkit.repro.lineup.AGENT_POLICIES`` and the ``gen`` tag of
``toolkit.repro.protocols.PROTOCOLS``; ``tests/test_claims_roles.py`` checks they agree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

#: What joins a controller label and its training seed (:func:`seed_label`).
SEED_TAG = ".seed"

#: The column :func:`pool_training_seeds` adds: the row's training seed (an integer ≥ 0).
TRAINING_SEED = "training_seed"


def seed_label(label: str, seed: int) -> str:
    """The row label of training seed ``seed`` (an integer ≥ 0) of the agent ``label``:
    ``label`` itself for seed 0 (the agents' rows as before), ``<label>.seed<k>`` for the
    others."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed_label: seed must be an integer >= 0, got {seed!r}")
    return label if seed == 0 else f"{label}{SEED_TAG}{int(seed)}"


def seed_of_label(label: str) -> tuple[str, int]:
    """(agent label, training seed) of a row label (:func:`seed_label`'s inverse); a label
    without the tag is seed 0 of itself."""
    base, tag, seed = label.rpartition(SEED_TAG)
    if tag and base and seed.isdigit():
        return base, int(seed)
    return label, 0


def _plain(v: object) -> object:
    """A numpy scalar as the Python value it holds (for error messages)."""
    return v.item() if isinstance(v, np.generic) else v


def pool_training_seeds(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with the rows of every agent's training seeds pooled under one label.

    Every row labelled ``<label>.seed<k>`` (:func:`seed_label`) is relabelled ``<label>``
    (the seed-0 label) and gets ``training_seed = k``; every other row gets
    ``training_seed = 0`` — unless ``df`` already has a ``training_seed`` column, whose
    values are kept for rows without a seed tag (so pooling twice changes nothing).
    Returns a new table (``training_seed`` as int64, after ``controller``); ``df`` is not
    changed. Raises ``ValueError`` when a tagged row's existing ``training_seed``
    contradicts its tag, when ``training_seed`` holds a value that is not an integer ≥ 0,
    or when two rows of one agent end up with the same training seed and trip
    (``setting``, ``seed``, where the table has them).
    """
    if "controller" not in df.columns:
        raise ValueError("pool_training_seeds: results table lacks column 'controller'")
    out = df.copy()
    parsed = [seed_of_label(str(c)) for c in out["controller"]]
    base = [b for b, _ in parsed]
    tagged = np.array([s for _, s in parsed], dtype=np.int64)
    is_tagged = np.array([b != str(c) for (b, _), c in zip(parsed, out["controller"],
                                                              strict=True)])
    if TRAINING_SEED in out.columns:
        old = pd.to_numeric(out[TRAINING_SEED], errors="coerce").to_numpy(float)
        bad = ~np.isnan(old) & ((old < 0) | (old != np.round(old)))
        bad |= np.isnan(old) & out[TRAINING_SEED].notna().to_numpy()
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"pool_training_seeds: training_seed must be an integer >= 0, "
                             f"got {_plain(out[TRAINING_SEED].iloc[i])!r} (controller "
                             f"{out['controller'].iloc[i]!r})")
        clash = is_tagged & ~np.isnan(old) & (old != tagged)
        if clash.any():
            i = int(np.flatnonzero(clash)[0])
            raise ValueError(f"pool_training_seeds: row labelled {out['controller'].iloc[i]!r}"
                             f" has training_seed {old[i]:g}, its label says {tagged[i]}")
        seeds = np.where(is_tagged, tagged, np.nan_to_num(old, nan=0.0)).astype(np.int64)
        out = out.drop(columns=TRAINING_SEED)
    else:
        seeds = tagged
    out["controller"] = base
    out.insert(int(out.columns.get_loc("controller")) + 1, TRAINING_SEED, seeds)
    keys = ["controller", TRAINING_SEED] + [k for k in ("setting", "seed") if k in out.columns]
    if len(keys) > 2:
        dup = out.duplicated(keys, keep=False).to_numpy()
        if dup.any():
            first = out[dup].iloc[0]
            same = dup & (out[keys] == first[keys]).all(axis=1).to_numpy()
            trip = ", ".join(f"{k}={first[k]}" for k in keys[2:])
            raise ValueError("pool_training_seeds: two rows of controller "
                             f"{first['controller']!r} with training seed "
                             f"{int(first[TRAINING_SEED])} drove the same trip ({trip}); "
                             f"their labels: {sorted(df['controller'][same].astype(str))}")
    return out


def training_seeds(df: pd.DataFrame) -> int:
    """How many distinct training seeds the rows of ``df`` carry (1 without the column)."""
    if TRAINING_SEED not in df.columns or df.empty:
        return 1
    return int(df[TRAINING_SEED].nunique())


@dataclass(frozen=True)
class AgentRole:
    """One set of agents the claims test: ``name`` (what they are), and network (``lstm``,
    ``transformer``) → the controller label of its agent in a results table."""

    name: str
    agents: tuple[tuple[str, str], ...]

    def labels(self) -> dict[str, str]:
        """network → controller label."""
        return dict(self.agents)


#: The agents' roles, in the order the claims print them.
AGENT_ROLES = (
    AgentRole("paper set-up agents (one model per network, trained on one setting)",
              (("lstm", "LSTM"), ("transformer", "TF"))),
    AgentRole("generalisation agents (trained across the train split's settings)",
              (("lstm", "LSTM-gen"), ("transformer", "TF-gen"))),
)
