"""Family ``actn``: the constant level, searched exhaustively over the fixed levels 0…10 (the
tuned constant baseline, BestFixed, toolkit/protocol.py ``tune_fixed_level``), scored on the
validation trips like every other family."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from toolkit.protocol import FIXED_LEVELS
from toolkit.tuning.families import Family, NoOptions, TrialContext
from toolkit.tuning.space import Choice, as_space
from toolkit.tuning.trips import score_spec

SPACE = as_space([
    Choice("level", FIXED_LEVELS, allowed=FIXED_LEVELS,
           help="the constant aggressiveness level of every section"),
], "actn")


def spec(params: dict[str, Any], options: Any, run_dir: Path | None = None) -> str:
    return f"actn:{int(params['level'])}"


def score(ctx: TrialContext) -> float:
    returns = score_spec(spec(ctx.params, ctx.options), ctx.trips, ctx.objective,
                         ctx.env_config, on_trip=ctx.report)
    ctx.extra["returns"] = returns
    return float(np.mean(returns))


FAMILY = Family(
    name="actn",
    description="a constant level (BestFixed): every level 0…10, exhaustively",
    space=SPACE, options=NoOptions, score=score, spec=spec,
    exhaustive=True, prunable=False,
)
