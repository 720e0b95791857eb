"""Tests of the paper's PPO agents (controllers.ppo): extractors, data regimes, save/load,
training improves reward, resume, argument errors, benchmark (paper §IV–V)."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from controllers.ppo import (
    EXTRACTORS,
    FEATURE_SCALES,
    POLICIES,
    TripSeedWrapper,
    controller_from_model,
    evaluate_rewards,
    feature_scales,
    level_from_action,
    load_agent,
    make_model,
    make_train_config,
    make_vec_env,
    resolve_env_config,
    save_agent,
    train,
    trip_pool,
)
from controllers.ppo.config import EXECUTION_FIELDS, TrainConfig, load_train_config
from controllers.ppo.extractors import LSTMExtractor, TransformerExtractor
from controllers.ppo.train import checkpoints
from envs.config import ConfigError
from envs.gym.env import SleepCruiseEnv
from envs.gym.record import STATE_FIELDS

torch.set_num_threads(1)

K, F = 5, len(STATE_FIELDS)
SPACE = gym.spaces.Box(0.0, np.inf, shape=(K, F), dtype=np.float32)
#: short trips (4 sections) and an infant that never wakes: the reward R(ε) then rises with
#: the level, so a policy that learns anything learns to drive faster.
EASY = {"route": {"length_m": 1200.0}, "sleep": {"threshold_mps2": 50.0}}
TINY = {"route": {"length_m": 600.0}}


def _obs(batch: int, seed: int = 0) -> torch.Tensor:
    """Plausible windows: features around their scales."""
    g = torch.Generator().manual_seed(seed)
    scale = torch.from_numpy(feature_scales())
    return torch.rand(batch, K, F, generator=g) * scale


# ------------------------------------------------------------------------------ extractors
@pytest.mark.parametrize("policy", POLICIES)
def test_extractor_shape_and_gradient_flow(policy: str) -> None:
    torch.manual_seed(0)
    ext = EXTRACTORS[policy](SPACE)
    out = ext(_obs(4))
    assert out.shape == (4, ext.features_dim) == (4, 128)
    out.square().sum().backward()
    for name, p in ext.named_parameters():
        assert p.grad is not None, f"{policy}: no gradient reaches {name}"
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"{policy}: zero gradient at {name}"
    # the observation scale is a saved, non-trainable buffer
    assert "obs_scale" in ext.state_dict()
    assert "obs_scale" not in dict(ext.named_parameters())
    np.testing.assert_allclose(ext.obs_scale.numpy(), [FEATURE_SCALES[f] for f in STATE_FIELDS])


def test_feature_scales_cover_the_state_vector() -> None:
    assert feature_scales().shape == (F,)
    with pytest.raises(KeyError, match="no observation scale"):
        feature_scales(("not_a_feature",))


def test_extractor_refuses_a_wrong_observation_space() -> None:
    with pytest.raises(ValueError, match="expected F = 14"):
        LSTMExtractor(gym.spaces.Box(0.0, 1.0, shape=(5, 13)))
    with pytest.raises(ValueError, match="shape \\(K, F\\)"):
        LSTMExtractor(gym.spaces.Box(0.0, 1.0, shape=(70,)))


def test_lstm_reads_the_window_oldest_first() -> None:
    torch.manual_seed(1)
    ext = LSTMExtractor(SPACE).eval()
    x = _obs(3, seed=1)
    with torch.no_grad():
        out = ext(x)
        # the same computation written out: per-step MLP, then the LSTM over t = 1..K in order
        _, (h, _) = ext.lstm(ext.mlp(x / ext.obs_scale))
        reversed_out = ext(x.flip(1))
    torch.testing.assert_close(out, h[-1])
    assert (out - reversed_out).abs().max() > 1e-3
    # the newest state vector matters: changing only V_i changes the features
    x2 = x.clone()
    x2[:, -1] += 1.0
    with torch.no_grad():
        assert (ext(x2) - out).abs().max() > 1e-4


def test_transformer_uses_order_and_the_class_token() -> None:
    torch.manual_seed(2)
    ext = TransformerExtractor(SPACE).eval()
    x = _obs(3, seed=2)
    with torch.no_grad():
        out = ext(x)
        assert (out - ext(x.flip(1))).abs().max() > 1e-3  # learned positions carry the order
        # the output is the class token's: recompute by hand
        tokens = torch.cat([ext.class_token.expand(3, -1, -1), ext.mlp(x / ext.obs_scale)], 1)
        torch.testing.assert_close(out, ext.encoder(tokens + ext.pos_embedding)[:, 0])
        # without positions the encoder is permutation-equivariant: reversal would not show
        pos = ext.pos_embedding.clone()
        ext.pos_embedding.zero_()
        torch.testing.assert_close(ext(x), ext(x.flip(1)), atol=1e-5, rtol=1e-5)
        ext.pos_embedding.copy_(pos)
    ext.train()
    ext(x).square().sum().backward()  # not .sum(): the final LayerNorm makes that constant
    assert ext.class_token.grad is not None and ext.class_token.grad.abs().sum() > 0
    assert ext.pos_embedding.grad is not None and ext.pos_embedding.grad.abs().sum() > 0


# ------------------------------------------------------------------------------ data regimes
def test_trip_pool_is_fixed_and_distinct() -> None:
    a, b = trip_pool(100, 0), trip_pool(100, 0)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == 100
    assert not np.array_equal(a, trip_pool(100, 1))
    with pytest.raises(ValueError, match="pool_size = 0"):
        trip_pool(0)


def test_pool_wrapper_draws_only_pool_trips_and_is_seeded() -> None:
    pool = trip_pool(5, 0)

    def draws(seed: int) -> list[int]:
        env = TripSeedWrapper(SleepCruiseEnv(config=TINY), "pool", pool=pool, seed=0)
        out = [env.reset(seed=seed)[1]["trip_seed"]]
        out += [env.reset()[1]["trip_seed"] for _ in range(9)]
        return out

    d = draws(3)
    assert set(d) <= set(pool.tolist())
    assert d == draws(3) and d != draws(4)
    env = TripSeedWrapper(SleepCruiseEnv(config=TINY), "pool", pool=pool)
    assert env.reset(options={"trip_seed": 7})[1]["trip_seed"] == 7  # explicit trip wins
    state = env.rng_state()
    nxt = env.draw_trip_seed()
    env.set_rng_state(state)
    assert env.draw_trip_seed() == nxt


def test_level_mapping() -> None:
    assert level_from_action(np.array([-1.0])) == 0.0
    assert level_from_action(np.array([0.0])) == 5.0
    assert level_from_action(np.array([1.0])) == 10.0
    assert level_from_action(np.array([7.0])) == 10.0
    assert level_from_action(-3.0) == 0.0


# ------------------------------------------------------------------------------ save / load
@pytest.mark.parametrize("policy", POLICIES)
def test_save_load_gives_identical_actions(policy: str, tmp_path: Path) -> None:
    cfg = resolve_env_config(TINY)
    model = make_model(policy, make_vec_env(cfg, seed=0), seed=0, lr=3e-3, n_steps=8)
    model.learn(16)  # two updates, so the weights are not the initial ones
    before = controller_from_model(model, cfg, policy)
    path = save_agent(model, tmp_path / "model", cfg, policy, {"seed": 0})
    after = load_agent(path, cfg)
    obs = _obs(20, seed=3).numpy()
    a = [before.act(o, {}) for o in obs]
    b = [after.act(o, {}) for o in obs]
    assert a == b
    assert all(0.0 <= x <= 10.0 for x in b)
    assert b == [after.act(o, {}) for o in obs]  # deterministic (dropout off)
    meta = json.loads((path / "model.json").read_text())
    assert meta["policy"] == policy and meta["observation_shape"] == [K, F]
    assert "torch" in meta["versions"] and "stable_baselines3" in meta["versions"]


def test_load_refuses_a_model_for_another_env(tmp_path: Path) -> None:
    cfg = resolve_env_config(TINY)
    model = make_model("mlp", make_vec_env(cfg), n_steps=8)
    path = save_agent(model, tmp_path / "m", cfg, "mlp")
    with pytest.raises(ValueError, match=r"observation shape: expected \(3, 14\).*found \(5, 14\)"):
        load_agent(path, {**TINY, "history_length": 3})
    with pytest.raises(ValueError, match="action_type: expected 'discrete', found 'continuous'"):
        load_agent(path, {**TINY, "action_type": "discrete"})
    with pytest.raises(ValueError, match="policy: expected 'lstm', found 'mlp'"):
        load_agent(path, cfg, policy="lstm")
    load_agent(path, {"route": {"length_m": 900.0}})  # another route is fine by default...
    with pytest.raises(ValueError, match=r"route.length_m: expected 900.0, found 600.0"):
        load_agent(path, {"route": {"length_m": 900.0}}, strict=True)  # ...but not strictly
    with pytest.raises(FileNotFoundError, match="no PPO model"):
        load_agent(tmp_path / "nowhere")
    agent = load_agent(path)
    with pytest.raises(ValueError, match=r"expects \(5, 14\)"):
        agent.act(np.zeros((4, 14), np.float32), {})


# ------------------------------------------------------------------------------ training
def test_training_improves_accumulated_reward(tmp_path: Path) -> None:
    """30 iterations × 20 sections (lr 3e-3, seed 0) on EASY; compared with the same
    network's initial weights on the same 10 held-out trips."""
    cfg = resolve_env_config(EASY)
    trips = list(range(5000, 5010))
    initial = controller_from_model(make_model("lstm", make_vec_env(cfg), seed=0, lr=3e-3),
                                    cfg, "lstm")
    before = evaluate_rewards(initial, cfg, trips)
    path = train("lstm", tmp_path / "run", iterations=30, env_config=EASY, seed=0, lr=3e-3,
                 progress=False, checkpoint_every=10)
    after = evaluate_rewards(load_agent(path, cfg), cfg, trips)
    assert after.mean() > before.mean() + 0.1, (before.mean(), after.mean())
    with (tmp_path / "run" / "rewards.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == list(range(1, 31))
    assert (tmp_path / "run" / "logs" / "run_000000" / "progress.csv").is_file()
    assert list((tmp_path / "run" / "logs" / "run_000000").glob("events.out.tfevents*"))


def test_resume_continues_from_the_latest_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "run"
    kw = {"env_config": TINY, "n_steps": 8, "progress": False, "checkpoint_every": 2,
          "data_regime": "pool", "pool_size": 10}
    train("mlp", run, iterations=3, **kw)
    assert [i for i, _ in checkpoints(run)] == [2, 3]
    with pytest.raises(FileExistsError, match="resume=True"):
        train("mlp", run, iterations=5, **kw)
    with pytest.raises(ValueError, match="lr: stored 0.0001, given 0.001"):
        train("mlp", run, iterations=5, resume=True, lr=1e-3, **kw)
    path = train("mlp", run, iterations=5, resume=True, **kw)
    meta = json.loads((path / "model.json").read_text())
    assert meta["iterations"] == 5 and meta["resumed_from_iteration"] == 3
    assert meta["num_timesteps"] == 5 * 8
    assert len(meta["trip_pool"]) == 10
    with (run / "rewards.csv").open() as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2, 3, 4, 5]
    assert train("mlp", run, iterations=5, resume=True, **kw) == path  # done: reused


def test_train_json_holds_the_config_and_older_runs_resume(tmp_path: Path) -> None:
    cfg = TrainConfig(policy="mlp", iterations=2, n_steps=8, env_config=TINY,
                      checkpoint_every=1)
    run = tmp_path / "run"
    path = train(cfg, run, progress=False)
    assert load_train_config(run / "train.json") == cfg
    assert json.loads((path / "model.json").read_text())["train_config"] == cfg.model_dump(
        mode="json")
    # a run written before TrainConfig: train.json held only the run's arguments
    old = {**cfg.run_key(), "iterations": 2}
    assert old["pool_size"] is None and old["batch_size"] == 8
    (run / "train.json").write_text(json.dumps(old))
    assert load_train_config(run / "train.json").run_key() == cfg.run_key()
    # execution fields may change on resume, iterations may grow; nothing else may
    more = make_train_config(cfg, iterations=3, checkpoint_every=5, keep_checkpoints=1)
    path = train(more, run, resume=True, progress=False)
    assert json.loads((path / "model.json").read_text())["resumed_from_iteration"] == 2
    assert [i for i, _ in checkpoints(run)] == [3]
    assert load_train_config(run / "train.json") == more
    with pytest.raises(ValueError, match="n_epochs: stored 10, given 3"):
        train(more, run, resume=True, progress=False, n_epochs=3)
    assert set(TrainConfig.model_fields) > EXECUTION_FIELDS
    assert tuple(EXTRACTORS) == POLICIES


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"policy": "gru"}, r"policy = 'gru': Input should be 'lstm', 'transformer' or 'mlp'"),
        ({"iterations": 0}, "iterations = 0: .*allowed 1 <= iterations"),
        ({"iterations": -5}, "iterations = -5: .*allowed 1 <= iterations"),
        ({"iterations": 2.5}, "iterations = 2.5: must be an integer"),
        ({"iterations": True}, "iterations = True: must be an integer"),
        ({"n_steps": 0}, "n_steps = 0: .*allowed 1 <= n_steps"),
        ({"n_envs": 0}, "n_envs = 0"),
        ({"lr": 0.0}, r"lr = 0.0: .*allowed 0.0 < lr < 1.0"),
        ({"lr": float("nan")}, r"lr = nan: .*allowed 0.0 < lr < 1.0"),
        ({"gamma": 1.5}, r"gamma = 1.5: .*allowed 0.0 < gamma <= 1.0"),
        ({"data_regime": "replay"}, r"data_regime = 'replay': Input should be 'fresh' or 'pool'"),
        ({"pool_size": 0}, "pool_size = 0"),
        ({"setting": -1}, r"setting = -1: .*allowed 0 <= setting \(or None\)"),
        ({"seed": -1}, "seed = -1"),
        ({"checkpoint_every": 0}, "checkpoint_every = 0"),
        ({"keep_checkpoints": 0}, "keep_checkpoints = 0"),
        ({"batch_size": 50}, "batch_size = 50: must be None or 1..n_steps\\*n_envs = 20"),
        ({"vec_env": "ray"}, "vec_env = 'ray'"),
        ({"n_epocs": 3}, "n_epocs = 3: unknown field"),
    ],
)
def test_training_argument_errors_are_clear(kwargs: dict, message: str, tmp_path: Path) -> None:
    args = {"policy": "lstm", **kwargs}
    with pytest.raises(ConfigError, match=message):
        make_train_config(args)
    with pytest.raises(ConfigError, match=message):
        train(args, tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()


def test_training_env_config_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="route.lenght_m"):
        train("lstm", tmp_path / "x", env_config={"route": {"lenght_m": 5}}, progress=False)


def test_discrete_action_type_trains_and_acts(tmp_path: Path) -> None:
    cfg = {**TINY, "action_type": "discrete"}
    path = train("mlp", tmp_path / "d", iterations=2, n_steps=8, env_config=cfg, progress=False)
    agent = load_agent(path, cfg)
    level = agent.act(_obs(1)[0].numpy(), {})
    assert level == round(level) and 0 <= level <= 10


# ------------------------------------------------------------------------------ benchmark, fig 3
def test_bench_train_reports_rates() -> None:
    from toolkit.bench.train import bench_train

    res = bench_train(("mlp",), iterations=3, n_steps=4, env_config=TINY)
    r = res["mlp"]
    assert r["iterations_per_second"] > 0
    assert r["seconds_for_paper_schedule"] > 0
    assert res["_machine"]["cpu_count"] >= 1
    assert res["_machine"]["env_s_for_paper_schedule"] == pytest.approx(
        res["_machine"]["env_step_s"] * 2000 * 20)
    with pytest.raises(ValueError, match="policies"):
        bench_train(("gru",))


def _fig3():
    path = Path(__file__).resolve().parents[1] / "paper_repro" / "fig3_convergence.py"
    spec = importlib.util.spec_from_file_location("fig3_convergence", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fig3_convergence"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_convergence_iteration_definition() -> None:
    fig3 = _fig3()
    t = np.arange(1, 401)
    curve = 1.0 - np.exp(-t / 40.0)  # reaches 95 % of its plateau at t ≈ 120
    it = fig3.convergence_iteration(curve, window=1)
    assert 110 <= it <= 130
    assert fig3.convergence_iteration(np.full(100, 0.5), window=5) == 1
    step = np.r_[np.zeros(50), np.ones(50)]
    assert fig3.convergence_iteration(step, window=1) == 51
    blip = np.r_[np.zeros(10), np.ones(30), np.zeros(5), np.ones(55)]
    assert fig3.reach_iteration(blip, window=1) == 11
    assert fig3.convergence_iteration(blip, window=1) == 46
    assert fig3.convergence_iteration(np.r_[np.ones(99), 0.0], window=1) is None
