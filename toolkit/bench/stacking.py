"""How the population trainer batches its members, measured: one PPO minibatch's forward and
backward pass (the paper's 20 samples per member, dropout on) for M members three ways.

* ``stacked`` — :mod:`controllers.ppo.population.networks`: hand-written grouped layers with a
  leading member dimension (what the trainer uses);
* ``vmap`` — ``torch.func.vmap`` over ``functional_call`` of the members' stacked state
  (``stack_module_state``; ``randomness="different"``), the other way the issue names;
* ``sequential`` — each member's own sb3 policy, one after another (what M single runs do).

Run ``python -m toolkit.bench.stacking [--members 4] [--policies lstm,transformer,mlp]``;
it prints milliseconds per pass. Besides speed, ``vmap`` cannot give each member its own dropout
masks from its own generator (it draws from the global one), so a member's training would
depend on the others: that alone rules it out (docs/performance.md, "Training a population").
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from controllers.ppo.config import POLICIES, make_train_config
from controllers.ppo.persistence import build_model
from controllers.ppo.population.networks import EXTRACTOR, StackedNetwork, StackedParameters

BATCH = 20


def _timed(fn: Callable[[], Any], repeats: int) -> float:
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def _vmap_pass(policies: Sequence[Any]) -> Callable[[torch.Tensor], Any]:
    from torch.func import functional_call, grad, stack_module_state, vmap

    params, buffers = stack_module_state(list(policies))
    extractor = copy.deepcopy(policies[0].features_extractor).to("meta")

    def loss(p: dict, b: dict, x: torch.Tensor) -> torch.Tensor:
        sub = {k[len(EXTRACTOR):]: v for k, v in p.items() if k.startswith(EXTRACTOR)}
        subb = {k[len(EXTRACTOR):]: v for k, v in b.items() if k.startswith(EXTRACTOR)}
        feats = functional_call(extractor, (sub, subb), (x,))
        mean = feats @ p["action_net.weight"].T + p["action_net.bias"]
        value = feats @ p["value_net.weight"].T + p["value_net.bias"]
        return mean.sum() + value.sum() + p["log_std"].exp().sum()

    g = vmap(grad(loss), in_dims=(0, 0, 0), randomness="different")
    return lambda obs: g(params, buffers, obs)


def _bench_one(policy: str, members: int, repeats: int) -> dict[str, float]:
    """:func:`bench_stacking` for one policy."""
    models = [build_model(make_train_config(policy, seed=s)) for s in range(members)]
    pols = [m.policy for m in models]
    for p in pols:
        p.set_training_mode(True)
    obs = torch.rand(members, BATCH, 5, 14)
    stacked = StackedParameters(pols)
    net = StackedNetwork(pols[0], [1.0] * members)
    gens = [torch.Generator().manual_seed(s) for s in range(members)]

    def stacked_pass() -> None:
        mean, std, value = net(stacked.views, obs, True, gens)
        stacked.backward(mean.sum() + value.sum() + std.sum())

    def sequential_pass() -> None:
        for k, m in enumerate(models):
            mean, std, value = m._gaussian(obs[k])
            m.policy.optimizer.zero_grad()
            (mean.sum() + value.sum() + std.sum()).backward()

    vm = _vmap_pass(pols)
    return {"stacked_s": _timed(stacked_pass, repeats),
            "vmap_s": _timed(lambda: vm(obs), repeats),
            "sequential_s": _timed(sequential_pass, repeats),
            "members": members, "batch_per_member": BATCH}


def bench_stacking(policies: Sequence[str] = POLICIES, members: int = 4,
                   repeats: int = 20) -> dict[str, dict[str, float]]:
    """Seconds per minibatch pass (forward + backward) of ``members`` members, per policy and
    way (module docstring); one torch thread."""
    torch.set_num_threads(1)
    return {policy: _bench_one(policy, members, repeats) for policy in policies}


def main(argv: Sequence[str] | None = None) -> None:
    import argparse
    import json
    import warnings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=4, help="members M (default 4)")
    ap.add_argument("--policies", default=",".join(POLICIES),
                    help="comma-separated networks (default all three)")
    ap.add_argument("--repeats", type=int, default=20, help="passes timed per way")
    args = ap.parse_args(argv)
    if args.members < 1:
        ap.error(f"--members = {args.members}: allowed >= 1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # vmap's per-sample fallback for nn.LSTM warns
        res = bench_stacking(tuple(args.policies.split(",")), args.members, args.repeats)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
