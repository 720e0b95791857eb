"""FastPPO (the lean rollout and update) trains bit for bit as stable-baselines3's PPO."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from controllers.ppo import make_model, make_vec_env
from controllers.ppo.config import resolve_env_config
from controllers.ppo.fast_ppo import FastPPO

EASY = {"route": {"length_m": 1200.0}}


def _trained(policy: str, lean: bool, env_config: dict, iterations: int = 3, n_steps: int = 8,
             **kw) -> PPO:
    cfg = resolve_env_config(env_config)
    model = make_model(policy, make_vec_env(cfg, seed=5), seed=5, n_steps=n_steps, lean=lean,
                       lr=3e-3, **kw)
    model.learn(total_timesteps=iterations * n_steps)
    return model


def _same_weights(a: PPO, b: PPO) -> None:
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert sa.keys() == sb.keys()
    for k, v in sa.items():
        torch.testing.assert_close(sb[k], v, rtol=0, atol=0, msg=f"{k} differs")


@pytest.mark.parametrize("policy", ["lstm", "transformer", "mlp"])
def test_fast_ppo_trains_bit_for_bit_as_sb3(policy: str) -> None:
    """Same rollouts (actions, values, log-probabilities, rewards), same weights, same optimiser
    state and the same logged losses after several iterations (dropout active in the update)."""
    fast, slow = _trained(policy, True, EASY), _trained(policy, False, EASY)
    assert type(fast) is FastPPO and type(slow) is PPO
    assert fast._lean()
    for name in ("observations", "actions", "values", "log_probs", "rewards", "returns",
                 "advantages", "episode_starts"):
        np.testing.assert_array_equal(getattr(fast.rollout_buffer, name),
                                      getattr(slow.rollout_buffer, name), err_msg=name)
    _same_weights(fast, slow)
    fo, so = fast.policy.optimizer.state_dict(), slow.policy.optimizer.state_dict()
    for key, state in so["state"].items():
        for k, v in state.items():
            torch.testing.assert_close(fo["state"][key][k], v, rtol=0, atol=0)
    assert fast._n_updates == slow._n_updates == 3 * 10
    for key in ("train/loss", "train/value_loss", "train/policy_gradient_loss",
                "train/approx_kl", "train/clip_fraction", "train/entropy_loss", "train/std"):
        assert fast.logger.name_to_value[key] == slow.logger.name_to_value[key], key
    assert fast.num_timesteps == slow.num_timesteps == 24
    assert [e["r"] for e in fast.ep_info_buffer] == [e["r"] for e in slow.ep_info_buffer]


def test_fast_ppo_bootstraps_truncated_episodes_as_sb3() -> None:
    """A route that ends within the rollout (truncation: the value of the terminal observation
    is added to the reward) is handled identically."""
    short = {"route": {"length_m": 600.0}}  # 2 sections: every episode ends within 8 steps
    fast, slow = _trained("mlp", True, short, iterations=2), _trained("mlp", False, short,
                                                                      iterations=2)
    starts = fast.rollout_buffer.episode_starts
    assert starts[1:].sum() >= 2  # episodes ended inside the rollout
    np.testing.assert_array_equal(fast.rollout_buffer.rewards, slow.rollout_buffer.rewards)
    _same_weights(fast, slow)


def test_fast_ppo_falls_back_to_sb3_for_other_policies() -> None:
    """A discrete level (a categorical policy) takes sb3's own rollout and update."""
    fast = _trained("mlp", True, {**EASY, "action_type": "discrete"}, iterations=2)
    slow = _trained("mlp", False, {**EASY, "action_type": "discrete"}, iterations=2)
    assert not fast._lean()
    _same_weights(fast, slow)
