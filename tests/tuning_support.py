"""Test support for the tuner: a synthetic family whose score is a known function of one
parameter, ``score(x) = -(x - optimum)**2`` (maximum 0 at ``optimum``), registered only by
the tests; run as a script it runs one tuning process on it (the multi-process tests)::

    python tests/tuning_support.py OUT TRIALS [SLEEP_S] [STORAGE]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from pydantic import Field

from envs.gym.env import SleepCruiseEnv
from toolkit.tuning.families import Family, FamilyOptions, TrialContext
from toolkit.tuning.registry import get_family, register_family
from toolkit.tuning.space import Float, as_space

NAME = "synthetic"


class SyntheticOptions(FamilyOptions):
    optimum: float = Field(3.0, ge=-100.0, le=100.0, description="where the maximum is")
    steps: int = Field(3, ge=1, le=100, description="intermediate reports per trial")
    sleep_s: float = Field(0.0, ge=0.0, le=60.0, description="wall time per step")
    burn_cpu_s: float = Field(0.0, ge=0.0, le=60.0, description="CPU time burnt per step")


SPACE = as_space([Float("x", 0.0, 10.0, limits=(-100.0, 100.0), help="the one parameter")],
                 NAME)


def score(ctx: TrialContext) -> float:
    value = -(float(ctx.params["x"]) - ctx.options.optimum) ** 2
    ctx.work_dir.mkdir(parents=True, exist_ok=True)
    (ctx.work_dir / "started").write_text(str(ctx.params["x"]))
    for step in range(ctx.options.steps):
        if ctx.options.sleep_s:
            time.sleep(ctx.options.sleep_s)
        if ctx.options.burn_cpu_s:
            t0 = time.process_time()
            while time.process_time() - t0 < ctx.options.burn_cpu_s:
                pass
        ctx.report(step, value, last=step == ctx.options.steps - 1)
    return value


def spec(params, options, run_dir=None) -> str:
    return f"synthetic:x={params['x']}"


FAMILY = Family(name=NAME, description="a known function of one parameter (tests only)",
                space=SPACE, options=SyntheticOptions, score=score, spec=spec)


def ensure_registered() -> Family:
    try:
        return get_family(NAME)
    except ValueError:
        return register_family(FAMILY)


if __name__ == "__main__":
    import os

    ensure_registered()
    from toolkit.tuning import tune

    go = os.environ.get("TUNE_GO_FILE")  # start together: say ready, wait for the go
    if go:
        Path(f"{go}.{os.getpid()}.ready").write_text("")
        while not Path(go).exists():
            time.sleep(0.05)

    out, trials = Path(sys.argv[1]), int(sys.argv[2])
    sleep_s = sys.argv[3] if len(sys.argv) > 3 else "0"
    storage = sys.argv[4] if len(sys.argv) > 4 else None
    tune(NAME, out, trials=trials, options={"sleep_s": sleep_s}, storage=storage,
         progress=False)


def spy_resets(monkeypatch) -> list[tuple[int | None, int]]:
    """Record every (setting, trip seed) an env is reset to while ``monkeypatch`` holds; the
    list it returns fills as envs reset (the protocol tests: no test trip is ever driven)."""
    seen: list[tuple[int | None, int]] = []
    reset = SleepCruiseEnv.reset

    def spy(self, *, seed=None, options=None):
        trip = (options or {}).get("trip_seed", seed)
        seen.append((self.config.traffic.setting_index, int(trip)))
        return reset(self, seed=seed, options=options)

    monkeypatch.setattr(SleepCruiseEnv, "reset", spy)
    return seen
