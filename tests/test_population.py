"""The population trainer (controllers.ppo.population) is the single run's algorithm.

A member of a population must train as a single :class:`~controllers.ppo.fast_ppo.FastPPO`
run of its seed does: the same actions, losses and parameters. Tolerances (measured): the
LSTM and the MLP stay within 1e-7 of the single run over 10 updates; the Transformer's losses
within 1e-5 and its parameters within 1e-4 (its eval-mode pass in a single run is torch's
fused encoder kernel, the population's is the same arithmetic in another order; Adam's
normalisation turns the rounding of a near-zero gradient into a step of up to the learning
rate). Nothing is bit for bit: a stacked matrix product sums in another order than
``addmm`` and ``nn.LSTM``'s oneDNN kernel.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from controllers.ppo.config import make_train_config
from controllers.ppo.model import model_from_config
from controllers.ppo.persistence import load_model
from controllers.ppo.population import MemberSpec, PopulationTrainer, train_population
from controllers.ppo.population.checkpoint import checkpoints
from controllers.ppo.training_env import make_vec_env

ITERATIONS = 10
N_STEPS = 8
STATS = ("train/policy_gradient_loss", "train/value_loss", "train/entropy_loss",
         "train/approx_kl", "train/loss")


def _config(policy: str, seed: int, **kw):
    return make_train_config(policy, iterations=kw.pop("iterations", ITERATIONS),
                             n_steps=N_STEPS, seed=seed, checkpoint_every=10**6, **kw)


class _Capture(BaseCallback):
    """Per iteration: the rollout's actions and the previous update's train/* values."""

    def __init__(self) -> None:
        super().__init__()
        self.actions: list[np.ndarray] = []
        self.stats: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        if self.actions:  # the update after the previous rollout has run
            self.stats.append(self._train_values())

    def _on_rollout_end(self) -> None:
        self.actions.append(self.model.rollout_buffer.actions.copy())

    def _train_values(self) -> dict[str, float]:
        return {k: float(self.model.logger.name_to_value[k]) for k in STATS}


def single_run(policy: str, seed: int, **kw) -> dict:
    """Today's FastPPO run: actions, losses and final parameters per iteration."""
    cfg = _config(policy, seed, **kw)
    env = make_vec_env(cfg.env_config, cfg.n_envs, cfg.data_regime, cfg.pool_seeds(), cfg.seed,
                       settings=cfg.settings)
    model = model_from_config(cfg, env)
    cap = _Capture()
    model.learn(total_timesteps=cfg.iterations * cfg.rollout_steps, callback=cap, log_interval=1)
    cap.stats.append(cap._train_values())
    env.close()
    return {"actions": np.stack(cap.actions)[:, :, 0, 0], "stats": cap.stats,
            "params": torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach()}


def population_run(specs: list[MemberSpec], out: Path) -> dict[str, dict]:
    """The population's per-member actions, losses and final parameters."""
    trainer = PopulationTrainer(specs, out, progress=False)
    actions: list[np.ndarray] = []
    stats: list[dict[str, np.ndarray]] = []
    rollout, update = trainer._rollout, trainer._update

    def _rollout() -> None:
        rollout()
        actions.append(trainer.buffer.actions[:, :, 0, 0].copy())

    def _update() -> dict[str, np.ndarray]:
        out_stats = update()
        stats.append(out_stats)
        return out_stats

    trainer._rollout, trainer._update = _rollout, _update  # type: ignore[method-assign]
    trainer.train()
    result = {}
    for k, spec in enumerate(specs):
        policy = load_model(out / spec.name)[0].policy
        result[spec.name] = {
            "actions": np.stack([a[k] for a in actions]),
            "stats": [{s: float(v[s][k]) for s in STATS} for v in stats],
            "params": torch.nn.utils.parameters_to_vector(policy.parameters()).detach()}
    return result


def assert_same_run(single: dict, member: dict, params_tol: float, loss_tol: float) -> None:
    assert member["actions"].shape == single["actions"].shape
    np.testing.assert_allclose(member["actions"], single["actions"], atol=loss_tol, rtol=0)
    assert len(member["stats"]) == len(single["stats"]) == ITERATIONS
    for it, (a, b) in enumerate(zip(single["stats"], member["stats"], strict=True)):
        for key in STATS:
            assert abs(a[key] - b[key]) <= loss_tol, (it, key, a[key], b[key])
    diff = (member["params"] - single["params"]).abs().max().item()
    assert diff <= params_tol, diff


TOLERANCES = {"lstm": (1e-5, 1e-5), "mlp": (1e-5, 1e-5), "transformer": (1e-4, 1e-5)}


@pytest.mark.parametrize("policy", ["lstm", "transformer", "mlp"])
def test_one_member_is_the_single_run(policy: str, tmp_path: Path) -> None:
    single = single_run(policy, 0)
    member = population_run([MemberSpec("seed0", _config(policy, 0))], tmp_path / "pop")
    assert_same_run(single, member["seed0"], *TOLERANCES[policy])


def test_members_are_their_single_runs_and_do_not_leak(tmp_path: Path) -> None:
    specs = [MemberSpec(f"seed{s}", _config("lstm", s)) for s in (0, 1, 2)]
    pop = population_run(specs, tmp_path / "pop")
    for s in (1, 2):
        assert_same_run(single_run("lstm", s), pop[f"seed{s}"], *TOLERANCES["lstm"])
    # permuted members: each member's numbers stay its own
    perm = population_run([specs[2], specs[0], specs[1]], tmp_path / "perm")
    for name in ("seed0", "seed1", "seed2"):
        assert (pop[name]["params"] - perm[name]["params"]).abs().max().item() <= 1e-6
        np.testing.assert_allclose(pop[name]["actions"], perm[name]["actions"], atol=1e-6)
    # and the members did learn different things
    assert (pop["seed0"]["params"] - pop["seed1"]["params"]).abs().max().item() > 1e-3


def test_members_with_their_own_settings_and_scalars(tmp_path: Path) -> None:
    a = _config("mlp", 0, setting=0, clip_range=0.1, ent_coef=0.01)
    b = _config("mlp", 1, setting=3, lr=3e-4, log_std_init=-1.0)
    pop = population_run([MemberSpec("a", a), MemberSpec("b", b)], tmp_path / "pop")
    assert_same_run(single_run("mlp", 0, setting=0, clip_range=0.1, ent_coef=0.01), pop["a"],
                    *TOLERANCES["mlp"])
    assert_same_run(single_run("mlp", 1, setting=3, lr=3e-4, log_std_init=-1.0), pop["b"],
                    *TOLERANCES["mlp"])
    assert json.loads((tmp_path / "pop" / "b" / "train.json").read_text())["setting"] == 3


def test_a_member_with_learning_rate_zero_does_not_move(tmp_path: Path) -> None:
    specs = [MemberSpec("learns", _config("lstm", 0, iterations=3)),
             MemberSpec("frozen", _config("lstm", 1, iterations=3, lr=1e-12))]
    trainer = PopulationTrainer(specs, tmp_path / "pop", progress=False)
    trainer._setup()
    trainer.optim.lr[1] = 0.0  # TrainConfig requires lr > 0; the optimiser takes 0
    before = trainer.params.flat()
    trainer._start_envs()
    for _ in range(3):
        trainer._rollout()
        trainer._update()
    after = trainer.params.flat()
    for m in trainer.members:
        m.env.close()
    assert torch.equal(after[1], before[1])
    assert (after[0] - before[0]).abs().max().item() > 1e-5


_CHILD = textwrap.dedent("""
    import sys
    from controllers.ppo.config import make_train_config
    from controllers.ppo.population import MemberSpec, train_population
    its, out = int(sys.argv[1]), sys.argv[2]
    specs = [MemberSpec(f"seed{s}", make_train_config("mlp", iterations=its, n_steps=8, seed=s,
                                                      checkpoint_every=2, keep_checkpoints=2))
             for s in (0, 1)]
    train_population(specs, out, resume=True, progress=False)
""")


def _specs(its: int) -> list[MemberSpec]:
    return [MemberSpec(f"seed{s}", make_train_config("mlp", iterations=its, n_steps=8, seed=s,
                                                     checkpoint_every=2, keep_checkpoints=2))
            for s in (0, 1)]


def _without_wall_s(rows: list[str]) -> list[str]:
    """rewards.csv rows without their last column (wall_s)."""
    return [r.rsplit(",", 1)[0] for r in rows]


def test_killed_and_resumed_equals_uninterrupted(tmp_path: Path) -> None:
    its = 40
    whole = tmp_path / "whole"
    train_population(_specs(its), whole, progress=False)
    killed = tmp_path / "killed"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    child = subprocess.Popen([sys.executable, str(script), str(its), str(killed)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and child.poll() is None:
        done = [k for k, _ in checkpoints(killed)]
        if done and 4 <= done[-1] < its:
            break
        time.sleep(0.05)
    assert child.poll() is None, "the run ended before it could be killed"
    child.send_signal(signal.SIGKILL)
    child.wait()
    stopped_at = checkpoints(killed)[-1][0]
    assert 4 <= stopped_at < its
    assert not (killed / "seed0" / "model" / "model.json").exists()
    with pytest.raises(FileExistsError):
        train_population(_specs(its), killed, progress=False)
    train_population(_specs(its), killed, resume=True, progress=False)
    for name in ("seed0", "seed1"):
        a = torch.nn.utils.parameters_to_vector(load_model(whole / name)[0].policy.parameters())
        b = torch.nn.utils.parameters_to_vector(load_model(killed / name)[0].policy.parameters())
        assert torch.equal(a, b), name
        rows_a = (whole / name / "rewards.csv").read_text().splitlines()
        rows_b = (killed / name / "rewards.csv").read_text().splitlines()
        assert len(rows_a) == len(rows_b) == its + 1
        assert _without_wall_s(rows_a) == _without_wall_s(rows_b)
        meta = json.loads((killed / name / "model" / "model.json").read_text())
        assert meta["resumed_from_iteration"] == stopped_at
    # a finished population resumes at once
    t0 = time.perf_counter()
    train_population(_specs(its), killed, resume=True, progress=False)
    assert time.perf_counter() - t0 < 5


def test_a_population_of_one_is_a_single_run(tmp_path: Path) -> None:
    from controllers.ppo.train import train

    cfg = make_train_config("mlp", iterations=3, n_steps=8, seed=4)
    (model,) = train_population([MemberSpec("seed4", cfg)], tmp_path / "pop", progress=False)
    assert model == tmp_path / "pop" / "seed4" / "model"
    assert not (tmp_path / "pop" / "population.json").exists()
    train(cfg, tmp_path / "single", progress=False)
    a = load_model(tmp_path / "pop" / "seed4")[0].policy.parameters()
    b = load_model(tmp_path / "single")[0].policy.parameters()
    assert torch.equal(torch.nn.utils.parameters_to_vector(a),
                       torch.nn.utils.parameters_to_vector(b))


def test_members_that_cannot_train_together_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="n_epochs"):
        PopulationTrainer([MemberSpec("a", _config("mlp", 0)),
                           MemberSpec("b", _config("mlp", 1, n_epochs=3))], tmp_path)
    with pytest.raises(ValueError, match="policy"):
        PopulationTrainer([MemberSpec("a", _config("mlp", 0)),
                           MemberSpec("b", _config("lstm", 1))], tmp_path)
    with pytest.raises(ValueError, match="member names"):
        PopulationTrainer([MemberSpec("a", _config("mlp", 0)),
                           MemberSpec("a", _config("mlp", 1))], tmp_path)
    with pytest.raises(ValueError, match="plain folder name"):
        PopulationTrainer([MemberSpec("../x", _config("mlp", 0))], tmp_path)
    with pytest.raises(ValueError, match="vec_env = 'subproc'"):
        PopulationTrainer([MemberSpec("a", _config("mlp", 0, vec_env="subproc"))], tmp_path)
    with pytest.raises(ValueError, match="device"):
        PopulationTrainer([MemberSpec("a", _config("mlp", 0, device="cuda"))], tmp_path)


def test_a_resume_with_other_members_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "pop"
    train_population(_specs(2), out, progress=False)
    other = [MemberSpec("seed0", make_train_config("mlp", iterations=2, n_steps=8, seed=5,
                                                   checkpoint_every=2, keep_checkpoints=2)),
             _specs(2)[1]]
    with pytest.raises(ValueError, match="differ from the stored population"):
        train_population(other, out, resume=True, progress=False)


def test_a_checkpoint_whose_replay_diverges_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "pop"
    specs = [MemberSpec(f"seed{s}", make_train_config("mlp", iterations=3, n_steps=5, seed=s,
                                                      checkpoint_every=1, keep_checkpoints=5))
             for s in (0, 1)]
    train_population(specs, out, progress=False)
    (out / "seed0" / "model" / "model.json").unlink()  # as if killed after the checkpoint
    found = checkpoints(out)
    for _, p in found[2:]:
        p.with_suffix(".json").unlink()  # resume from the checkpoint after 2 iterations
    pt = found[1][1]
    # the env or map changed since: what the replay rebuilds is not what the run saw
    tensors = torch.load(pt, weights_only=True)
    tensors["last_obs"][1] += 0.5
    torch.save(tensors, pt)
    with pytest.raises(ValueError, match="'seed1': replaying its trips in flight did not "
                                         "reproduce the stored observation"):
        train_population(specs, out, resume=True, progress=False)
