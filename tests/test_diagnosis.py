"""The PPO diagnosis grid (toolkit.diagnosis, ``sleepcruise diagnose``): the runs it trains,
the continuation of the long schedule, the clip detector and the table it writes."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from controllers.ppo.agent import load_agent
from toolkit.diagnosis import (
    DIAGNOSIS_CSV,
    EARLY,
    LONG,
    PAPER,
    DiagnosisOptions,
    grid,
    raw_action_stats,
    run_diagnosis,
    run_path,
    summary,
)

SHORT = {"route": {"length_m": 1500.0}}


@pytest.fixture(scope="module")
def small_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnosis")
    opts = DiagnosisOptions(out=out, policy="mlp", reference=None, seeds=1, iterations=2,
                            long_iterations=3, variants=("default", "entropy-0.01"),
                            early_variants=("separate-extractors",), early_iterations=2,
                            workers=1, trip_settings=2, trip_seeds=1, env_config=SHORT)
    paths = run_diagnosis(opts)
    return opts, paths


def test_grid_runs_and_table(small_grid):
    opts, paths = small_grid
    table = pd.read_csv(opts.out / DIAGNOSIS_CSV)
    assert sorted(zip(table.variant, table.schedule, table.iterations, strict=True)) == [
        ("default", LONG, 3), ("default", PAPER, 2), ("entropy-0.01", PAPER, 2),
        ("separate-extractors", EARLY, 2)]
    assert (table.trips == 2).all()
    assert table.mean_level.between(0.0, 10.0).all()
    assert table.clipped_share.between(0.0, 1.0).all()
    stored = json.loads((run_path(opts.out, "mlp", "entropy-0.01", PAPER, 0)
                         / "train.json").read_text())
    assert stored["ent_coef"] == 0.01 and stored["iterations"] == 2
    assert stored["env_config"]["map"]["kind"] == "town07"  # Fig. 3's generated maps
    separate = json.loads((run_path(opts.out, "mlp", "separate-extractors", EARLY, 0)
                           / "train.json").read_text())
    assert separate["share_features_extractor"] is False
    assert any(str(p).endswith("fig_diagnosis.png") for p in paths)
    assert set(json.loads((opts.out / "feature_scale.json").read_text())) == {"mlp"}
    cached = json.loads((run_path(opts.out, "mlp", "default", PAPER, 0)
                         / "raw_action_stats.json").read_text())
    assert cached["key"]["iterations"] == 2 and cached["stats"]["clipped_share"] == float(
        table.query("variant == 'default' and schedule == 'paper'").clipped_share.iloc[0])
    s = summary(table)
    assert set(s.columns) >= {"seeds", "collapsed", "policy_level_mean", "mean_level",
                              "raw_mean_median"}


def test_long_run_continues_the_paper_run(small_grid):
    """The long schedule is the paper run continued, not a new run: its first iterations are
    the paper run's rows (same episodes, same rewards)."""
    opts, _ = small_grid
    cols = ["iteration", "timesteps", "episodes", "ep_reward_mean", "step_reward_mean"]
    paper = pd.read_csv(run_path(opts.out, "mlp", "default", PAPER, 0) / "rewards.csv")
    long = pd.read_csv(run_path(opts.out, "mlp", "default", LONG, 0) / "rewards.csv")
    assert len(paper) == 2 and len(long) == 3
    pd.testing.assert_frame_equal(long[cols].iloc[:2], paper[cols])


def test_clip_detector_separates_inside_from_saturated(small_grid):
    """μ pushed to −50 (far below the clip at −1): every decision is clipped, the agent
    drives level 0; the untrained head (sb3's gain-0.01 init, μ ≈ 0) is not clipped."""
    opts, _ = small_grid
    model_dir = run_path(opts.out, "mlp", "default", PAPER, 0) / "model"
    inside = raw_action_stats(load_agent(model_dir), [170], 1000, SHORT)
    assert inside["clipped_share"] == 0.0 and abs(inside["raw_mean_median"]) < 1.0
    agent = load_agent(model_dir)
    with torch.no_grad():
        agent.model.policy.action_net.weight.zero_()
        agent.model.policy.action_net.bias.fill_(-50.0)
    saturated = raw_action_stats(agent, [170], 1000, SHORT)
    assert saturated["clipped_share"] == 1.0 and saturated["policy_level_mean"] == 0.0
    assert 4.0 < inside["policy_level_mean"] < 6.0  # μ ≈ 0: level ≈ 5
    assert saturated["raw_mean_median"] == pytest.approx(-50.0)
    assert saturated["sigma_mean"] == pytest.approx(float(np.exp(-1.5)), rel=0.05)


def test_grid_order_and_bad_options(tmp_path):
    runs = grid(DiagnosisOptions(out=tmp_path, seeds=2))
    long = [r for r in runs if r.schedule == LONG]
    early = [r for r in runs if r.schedule == EARLY]
    assert len(runs) == 2 * 5 + 2 * 2 + 2 and len(long) == 2
    assert [(r.variant, r.iterations) for r in early] == [
        ("separate-extractors", 500), ("output-scaled", 500)] * 2
    assert runs[-2:] == long and all(r.start_from is not None for r in long)
    with pytest.raises(ValueError, match="variants \\['nope'\\]"):
        DiagnosisOptions(variants=("nope",))
    with pytest.raises(ValueError, match="policy = 'gru'"):
        DiagnosisOptions(policy="gru")
    with pytest.raises(ValueError, match="map = 'town08'"):
        DiagnosisOptions(map_kind="town08")
    with pytest.raises(ValueError, match="long_iterations = 100"):
        DiagnosisOptions(iterations=200, long_iterations=100)


def test_output_scaled_transformer_is_the_same_network_with_scaled_features() -> None:
    """``transformer_output_scale`` multiplies the extractor's output and adds no parameter;
    the other networks refuse it."""
    from controllers.ppo.config import make_train_config
    from controllers.ppo.persistence import build_model

    base = build_model(make_train_config("transformer", seed=3)).policy
    scaled = build_model(make_train_config("transformer", seed=3,
                                           transformer_output_scale=0.125)).policy
    assert sum(p.numel() for p in base.parameters()) == sum(
        p.numel() for p in scaled.parameters())
    obs = torch.rand((4, *base.observation_space.shape))
    base.set_training_mode(False)
    scaled.set_training_mode(False)
    with torch.no_grad():
        torch.testing.assert_close(scaled.features_extractor(obs),
                                   0.125 * base.features_extractor(obs))
    with pytest.raises(ValueError, match="only the transformer policy has it"):
        make_train_config("lstm", transformer_output_scale=0.5)


def test_untrained_transformer_features_have_the_layernorm_scale() -> None:
    """The Transformer's features leave a LayerNorm (gain 1, bias 0 untrained), so each has
    |f|₂ = √128 up to its ε; the LSTM's hidden state starts far smaller."""
    from toolkit.diagnosis import untrained_feature_scale

    tf = untrained_feature_scale("transformer", SHORT, 170, 1000)
    lstm = untrained_feature_scale("lstm", SHORT, 170, 1000)
    assert tf["l2"] == pytest.approx(128 ** 0.5, rel=1e-3)
    assert tf["decisions"] >= 2 and lstm["l1"] < tf["l1"] / 10


def test_collapse_iteration_reads_the_reward_log() -> None:
    from toolkit.diagnosis import collapse_iteration

    log = pd.DataFrame({"iteration": range(1, 11), "episodes": [1] * 10,
                        "wake_rate": [1, 0, 1, 0, 0, 0, 0, 0, 0, 0]})
    assert collapse_iteration(log, raw_mean=-50.0) == 4  # last wake-up at 3
    up = log.assign(wake_rate=[0, 1, 0, 1, 1, 1, 1, 1, 1, 1])
    assert collapse_iteration(up, raw_mean=+50.0) == 4  # every episode wakes from 4
    assert collapse_iteration(log.assign(wake_rate=[0] * 9 + [1]), raw_mean=-50.0) is None


def test_the_remedy_file_trains_what_the_diagnosis_reads_at_the_paper_schedule():
    """experiments/transformer_remedy.json (docs/results.md's remedy at the paper's schedule,
    trained with ``sleepcruise train --train-config``) is the config the diagnosis trains for
    its ``output-scaled`` variant, seed by seed, so ``sleepcruise diagnose`` may read those
    runs as its own."""
    from pathlib import Path

    from controllers.ppo.config import make_train_config
    from envs.config import load_config_file
    from toolkit.diagnosis import VARIANTS
    from toolkit.repro.options import Fig3Options
    from toolkit.repro.training import agent_config

    raw = load_config_file(Path(__file__).resolve().parents[1] / "experiments"
                           / "transformer_remedy.json")
    opts = DiagnosisOptions(map_kind="carla-town07")
    fig3 = Fig3Options(setting=0, data_regime="pool", lr=1e-4, n_steps=20)
    for seed in (0, 4):
        want = agent_config("transformer", iterations=opts.iterations, seed=seed, opts=fig3,
                            **VARIANTS["output-scaled"], env_config=opts.env)
        got = make_train_config({**raw, "seed": seed, "env_config": opts.env})
        assert got == want
    assert raw["transformer_output_scale"] == pytest.approx(128 ** -0.5)
