"""Adam and gradient clipping for a population, each member on its own: per-member learning
rates and gradient-norm bounds over stacked ``(M, *shape)`` parameters.

Each member's step is torch's own fused Adam kernel (``torch._fused_adam_``, what
``torch.optim.Adam(fused=True)`` runs and a single run uses:
:func:`controllers.ppo.model.adam_kwargs`) on that member's rows of every parameter: the
arithmetic of a single run's step, at the member's learning rate. A learning rate of 0 leaves
that member's parameters exactly as they were. Clipping is sb3's ``clip_grad_norm_`` per
member: the gradient is scaled by ``min(1, max_norm / (‖g‖ + 1e-6))``, ‖g‖ over all of that
member's parameters.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def clip_grad_norm_(grads: Sequence[torch.Tensor], max_norm: torch.Tensor) -> torch.Tensor:
    """Scale each member's gradients (tensors (M, *shape)) in place to a total norm ≤
    ``max_norm`` (M,); returns the norms before clipping (M,)."""
    M = max_norm.shape[0]
    per_tensor = torch.stack([torch.linalg.vector_norm(g.reshape(M, -1), dim=1) for g in grads])
    norms = torch.linalg.vector_norm(per_tensor, dim=0)
    coef = torch.clamp(max_norm / (norms + 1e-6), max=1.0)
    for g in grads:
        g.mul_(coef.view(M, *([1] * (g.dim() - 1))))
    return norms


class PopulationAdam:
    """Adam over stacked parameters, one learning rate per member.

    Args:
        params: the stacked parameters (updated in place), each (M, *shape).
        lrs: each member's learning rate.
        betas, eps: Adam's (sb3's PPO: (0.9, 0.999), eps 1e-5).
    """

    def __init__(self, params: Sequence[torch.Tensor], lrs: Sequence[float],
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-5) -> None:
        self.n_members = params[0].shape[0]
        if len(lrs) != self.n_members:
            raise ValueError(f"{len(lrs)} learning rates for {self.n_members} members")
        self.params = list(params)
        self.lr = [float(x) for x in lrs]
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.exp_avg = [torch.zeros_like(p, requires_grad=False) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, requires_grad=False) for p in self.params]
        self._rows = [([p[m] for p in self.params], [a[m] for a in self.exp_avg],
                       [a[m] for a in self.exp_avg_sq]) for m in range(self.n_members)]
        self.steps = 0

    @torch.no_grad()
    def step(self, grads: Sequence[torch.Tensor]) -> None:
        """One Adam step of every member with gradients ``grads`` (as the parameters)."""
        self.steps += 1
        for m, lr in enumerate(self.lr):
            if lr == 0.0:
                continue  # nothing moves (the moments of a frozen member are not needed)
            params, exp_avg, exp_avg_sq = self._rows[m]
            torch._fused_adam_(
                params, [g[m] for g in grads], exp_avg, exp_avg_sq, [],
                [torch.tensor(float(self.steps)) for _ in params], amsgrad=False, lr=lr,
                beta1=self.beta1, beta2=self.beta2, weight_decay=0.0, eps=self.eps,
                maximize=False, grad_scale=None, found_inf=None)

    def state(self) -> dict[str, torch.Tensor | int]:
        """Everything a resumed run needs: the moments, flat (M, P), and the step count."""
        M = self.n_members
        return {"exp_avg": torch.cat([a.reshape(M, -1) for a in self.exp_avg], dim=1),
                "exp_avg_sq": torch.cat([a.reshape(M, -1) for a in self.exp_avg_sq], dim=1),
                "steps": self.steps}

    def load_state(self, state: dict[str, torch.Tensor | int]) -> None:
        """Restore a :meth:`state`."""
        M = self.n_members
        n = sum(p[0].numel() for p in self.params)
        for key in ("exp_avg", "exp_avg_sq"):
            value = state[key]
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != (M, n):
                raise ValueError(f"optimizer state {key}: expected a tensor of shape {(M, n)}")
            offset = 0
            for a in getattr(self, key):
                size = a[0].numel()
                a.copy_(value[:, offset:offset + size].view_as(a))
                offset += size
        self.steps = int(state["steps"])
