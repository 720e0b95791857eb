"""The paper's three networks with a leading *member* dimension: K PPO members' forward passes
as one set of batched tensor operations (paper §IV, Fig. 2; :mod:`controllers.ppo.extractors`).

Why hand-written grouped layers rather than ``torch.func.vmap`` over ``functional_call``:
both batch the members' arithmetic, but a member's training must be *the same algorithm* as a
single :class:`~controllers.ppo.fast_ppo.FastPPO` run, and that includes its dropout masks
(LSTM between layers, the Transformer's four dropout sites per layer). ``vmap`` draws its
randomness from the one global generator (``randomness="different"`` or ``"same"``), so a
member's masks would depend on the other members; here each member draws its masks from its
own ``torch.Generator`` in the order, shape and memory layout torch's own modules draw them on
CPU (measured: ``nn.LSTM`` fills its inter-layer mask time-major; ``MultiheadAttention``'s
output mask is time-major too, the attention and feed-forward masks batch-major). Member k of
a population therefore sees exactly the masks a single run of seed k sees.

Every linear layer is one ``baddbmm`` over the members (weights ``(M, out, in)``); the LSTM
runs its K = 5 steps as batched matrix products; attention is batched over members, the
window and heads. Each parameter is one ``(M, *shape)`` tensor (:class:`StackedParameters`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from controllers.ppo.extractors import LSTMExtractor, MLPExtractor, TransformerExtractor

#: prefix of the shared extractor's parameters in an sb3 policy's state dict
EXTRACTOR = "features_extractor."


@dataclass(frozen=True)
class Slot:
    """Where one parameter lives in the flat ``(M, P)`` tensor."""

    name: str
    shape: tuple[int, ...]
    offset: int

    @property
    def numel(self) -> int:
        return math.prod(self.shape)


class StackedParameters:
    """The members' parameters stacked: one ``(M, *shape)`` leaf tensor per parameter of an sb3
    policy, in the order of its ``named_parameters()`` (:attr:`views`: name → tensor, the
    tensors autograd differentiates). Gradients are taken, not accumulated
    (:meth:`backward`)."""

    def __init__(self, policies: Sequence[nn.Module]) -> None:
        if not policies:
            raise ValueError("a population needs at least one member")
        named = [list(p.named_parameters()) for p in policies]
        self.slots: list[Slot] = []
        offset = 0
        for name, tensor in named[0]:
            self.slots.append(Slot(name, tuple(tensor.shape), offset))
            offset += tensor.numel()
        for i, other in enumerate(named[1:], 1):
            if [(n, tuple(t.shape)) for n, t in other] != [(s.name, s.shape) for s in self.slots]:
                raise ValueError(f"member {i}: its network differs from member 0's in shape; "
                                 "a population trains members of one network shape")
        self.n_members = len(policies)
        self.n_params = offset
        self.views: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            for j, s in enumerate(self.slots):
                stacked = torch.stack([pairs[j][1].detach() for pairs in named]).contiguous()
                self.views[s.name] = stacked.requires_grad_(True)
        self.leaves = [self.views[s.name] for s in self.slots]
        #: each member's own rows of every parameter (persistent views: updated in place)
        self.rows = [[t[m] for t in self.leaves] for m in range(self.n_members)]

    def backward(self, loss: torch.Tensor) -> list[torch.Tensor]:
        """The gradients of ``loss`` with respect to every stacked parameter (M, *shape),
        contiguous (the fused optimiser walks a gradient's memory in its parameter's order; a
        weight's gradient through ``w.transpose`` comes back transposed)."""
        grads = torch.autograd.grad(loss, self.leaves, materialize_grads=True)
        return [g.contiguous() for g in grads]

    def flat(self) -> torch.Tensor:
        """Every member's parameters as one ``(M, P)`` tensor (a copy)."""
        with torch.no_grad():
            return torch.cat([t.reshape(self.n_members, -1) for t in self.leaves], dim=1)

    def load_flat(self, flat: torch.Tensor) -> None:
        """Overwrite every member's parameters from a :meth:`flat` tensor."""
        if tuple(flat.shape) != (self.n_members, self.n_params):
            raise ValueError(f"parameters of shape {tuple(flat.shape)}, expected "
                             f"{(self.n_members, self.n_params)}")
        with torch.no_grad():
            for s, t in zip(self.slots, self.leaves, strict=True):
                t.copy_(flat[:, s.offset:s.offset + s.numel].view_as(t))

    def member_vector(self, member: int) -> torch.Tensor:
        """Member ``member``'s parameters, flat, in ``named_parameters()`` order (a copy)."""
        with torch.no_grad():
            return torch.cat([t[member].reshape(-1) for t in self.leaves])


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-member ``x @ w.T + b``: x ``(M, N, in)``, w ``(M, out, in)``, b ``(M, out)``."""
    return torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))


def _masks(p: float, generators: Sequence[torch.Generator],
           shape: tuple[int, ...]) -> torch.Tensor:
    """Each member's dropout noise ``mask / (1 − p)`` (M, *shape), the mask drawn from its own
    generator in ``shape`` (the layout torch's module draws it in: ``at::dropout`` on CPU
    fills ``bernoulli_(1 − p)`` and multiplies the input by ``mask / (1 − p)``)."""
    keep = 1.0 - p
    return torch.stack([torch.empty(shape).bernoulli_(keep, generator=g)
                        for g in generators]).div_(keep)


def _dropout(x: torch.Tensor, p: float, generators: Sequence[torch.Generator],
             mask_shape: tuple[int, ...]) -> torch.Tensor:
    """Dropout of ``x`` (M, *mask_shape) with each member's own mask (:func:`_masks`)."""
    return x * _masks(p, generators, mask_shape)


class StackedNetwork:
    """Forward pass of K members of one network: features → (action mean, value).

    ``template``: one member's sb3 policy (the shapes and hyper-parameters of its extractor);
    ``output_scales``: each member's Transformer output scale (1 elsewhere).
    """

    def __init__(self, template: nn.Module, output_scales: Sequence[float]) -> None:
        ext = template.features_extractor
        self.obs_scale = ext.obs_scale.detach().clone()
        self.window, self.n_features = ext.window, ext.n_features
        self.kind: str
        if isinstance(ext, LSTMExtractor):
            self.kind = "lstm"
            self.mlp_layers = sum(isinstance(m, nn.Linear) for m in ext.mlp)
            self.lstm_layers = ext.lstm.num_layers
            self.hidden = ext.lstm.hidden_size
            self.dropout = float(ext.lstm.dropout)
        elif isinstance(ext, TransformerExtractor):
            self.kind = "transformer"
            self.mlp_layers = sum(isinstance(m, nn.Linear) for m in ext.mlp)
            layer = ext.encoder.layers[0]
            self.n_layers = len(ext.encoder.layers)
            self.n_heads = layer.self_attn.num_heads
            self.d_model = layer.self_attn.embed_dim
            self.dropout = float(layer.dropout.p)
            self.eps = float(layer.norm1.eps)
            self.final_eps = float(ext.encoder.norm.eps)
        elif isinstance(ext, MLPExtractor):
            self.kind = "mlp"
            self.mlp_layers = sum(isinstance(m, nn.Linear) for m in ext.net)
        else:
            raise ValueError(f"no stacked version of the extractor {type(ext).__name__}")
        self.output_scale = torch.tensor(list(output_scales), dtype=torch.float32).view(-1, 1)
        self.scaled_output = bool((self.output_scale != 1.0).any())

    # ------------------------------------------------------------------ pieces
    def _mlp(self, P: dict[str, torch.Tensor], x: torch.Tensor, prefix: str) -> torch.Tensor:
        for i in range(self.mlp_layers):
            x = F.relu(_linear(x, P[f"{prefix}.{2 * i}.weight"], P[f"{prefix}.{2 * i}.bias"]))
        return x

    def _lstm(self, P: dict[str, torch.Tensor], x: torch.Tensor, train: bool,
              gens: Sequence[torch.Generator] | None) -> torch.Tensor:
        """x (M, B, K, H) batch-major → the last layer's hidden state after step K (M, B, H)."""
        seq = x.transpose(1, 2)  # (M, K, B, H): the LSTM's time-major layout
        for layer in range(self.lstm_layers):
            seq = StackedLSTMLayer.apply(seq, P[f"lstm.weight_ih_l{layer}"],
                                         P[f"lstm.weight_hh_l{layer}"],
                                         P[f"lstm.bias_ih_l{layer}"],
                                         P[f"lstm.bias_hh_l{layer}"])
            if layer < self.lstm_layers - 1 and train and self.dropout > 0:
                assert gens is not None
                M, K, B, H = seq.shape
                seq = _dropout(seq, self.dropout, gens, (K, B, H))
        return seq[:, -1]

    @staticmethod
    def _layer_norm(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor,
                    eps: float) -> torch.Tensor:
        """LayerNorm over the last dim with per-member affine w, b (M, d); x (M, ..., d)."""
        shape = (w.shape[0],) + (1,) * (x.dim() - 2) + (w.shape[1],)
        return F.layer_norm(x, (x.shape[-1],), eps=eps) * w.view(shape) + b.view(shape)

    def _encoder_layer(self, P: dict[str, torch.Tensor], x: torch.Tensor, i: int, train: bool,
                       gens: Sequence[torch.Generator] | None, last: bool) -> torch.Tensor:
        """One pre-norm encoder layer (``norm_first``) on x (M, B, L, d).

        ``last``: only the class token's output is used after this layer, so only its query,
        attention row, output projection and feed-forward are computed (M, B, 1, d): the same
        numbers for that token, a third of the layer's arithmetic. Every dropout mask is still
        drawn whole (the generators advance as the full layer's would) and the class token's
        part of it used."""
        M, B, L, d = x.shape
        nh, hd = self.n_heads, d // self.n_heads
        pre = f"encoder.layers.{i}."
        drop = train and self.dropout > 0
        w_in, b_in = P[pre + "self_attn.in_proj_weight"], P[pre + "self_attn.in_proj_bias"]
        y = self._layer_norm(x, P[pre + "norm1.weight"], P[pre + "norm1.bias"], self.eps)
        n_q = 1 if last else L
        if last:
            kv = _linear(y.reshape(M, B * L, d), w_in[:, d:], b_in[:, d:]).view(M, B, L, 2, nh, hd)
            k, v = (kv[:, :, :, j].permute(0, 1, 3, 2, 4) for j in range(2))
            q = _linear(y[:, :, 0], w_in[:, :d], b_in[:, :d]).view(M, B, 1, nh, hd)
            q = q.permute(0, 1, 3, 2, 4)
            x = x[:, :, :1]
        else:
            qkv = _linear(y.reshape(M, B * L, d), w_in, b_in).view(M, B, L, 3, nh, hd)
            q, k, v = (qkv[:, :, :, j].permute(0, 1, 3, 2, 4) for j in range(3))  # (M,B,h,L,hd)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1)  # (M,B,h,n_q,L)
        if drop:
            att = att * _masks(self.dropout, gens, (B, nh, L, L))[..., :n_q, :]  # type: ignore[arg-type]
        o = (att @ v).permute(0, 1, 3, 2, 4).reshape(M, B * n_q, d)
        o = _linear(o, P[pre + "self_attn.out_proj.weight"],
                    P[pre + "self_attn.out_proj.bias"]).view(M, B, n_q, d)
        if drop:  # MultiheadAttention hands back a time-major tensor: its mask is (L, B, d)
            o = o * _masks(self.dropout, gens, (L, B, d))[:, :n_q].transpose(1, 2)  # type: ignore[arg-type]
        x = x + o
        y = self._layer_norm(x, P[pre + "norm2.weight"], P[pre + "norm2.bias"], self.eps)
        y = F.relu(_linear(y.reshape(M, B * n_q, d), P[pre + "linear1.weight"],
                           P[pre + "linear1.bias"]))
        if drop:
            mask = _masks(self.dropout, gens, (B, L, y.shape[-1]))  # type: ignore[arg-type]
            y = y * mask[:, :, :n_q].reshape(M, B * n_q, -1)
        y = _linear(y, P[pre + "linear2.weight"], P[pre + "linear2.bias"]).view(M, B, n_q, d)
        if drop:
            y = y * _masks(self.dropout, gens, (B, L, d))[:, :, :n_q]  # type: ignore[arg-type]
        return x + y

    def _transformer(self, P: dict[str, torch.Tensor], x: torch.Tensor, train: bool,
                     gens: Sequence[torch.Generator] | None) -> torch.Tensor:
        """x (M, B, K, d) → the class token's output (M, B, d)."""
        M, B, _, d = x.shape
        cls = P["class_token"].view(M, 1, 1, d).expand(M, B, 1, d)
        z = torch.cat([cls, x], dim=2) + P["pos_embedding"].view(M, 1, -1, d)
        for i in range(self.n_layers):
            z = self._encoder_layer(P, z, i, train, gens, last=i == self.n_layers - 1)
        out = self._layer_norm(z[:, :, 0], P["encoder.norm.weight"], P["encoder.norm.bias"],
                               self.final_eps)
        return out * self.output_scale.view(M, 1, 1) if self.scaled_output else out

    # ------------------------------------------------------------------ the whole pass
    def features(self, params: dict[str, torch.Tensor], obs: torch.Tensor, train: bool,
                 generators: Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """The extractor's output (M, B, features) of observations (M, B, K, F)."""
        M, B = obs.shape[:2]
        P = {n[len(EXTRACTOR):]: t for n, t in params.items() if n.startswith(EXTRACTOR)}
        x = obs.float().reshape(M, B, self.window, self.n_features) / self.obs_scale
        if self.kind == "mlp":
            return self._mlp(P, x.reshape(M, B, -1), "net")
        x = self._mlp(P, x.reshape(M, B * self.window, -1), "mlp")
        x = x.view(M, B, self.window, -1)
        if self.kind == "lstm":
            return self._lstm(P, x, train, generators)
        return self._transformer(P, x, train, generators)

    def __call__(self, params: dict[str, torch.Tensor], obs: torch.Tensor, train: bool,
                 generators: Sequence[torch.Generator] | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action mean (M, B, A), σ (M, 1, A), value (M, B)) of observations (M, B, K, F)."""
        feats = self.features(params, obs, train, generators)
        mean = _linear(feats, params["action_net.weight"], params["action_net.bias"])
        value = _linear(feats, params["value_net.weight"], params["value_net.bias"])
        std = params["log_std"].exp().unsqueeze(1)
        return mean, std, value.squeeze(-1)


class StackedLSTMLayer(torch.autograd.Function):
    """One LSTM layer of M members over K steps (torch's gate order i, f, g, o), with its
    backward pass written out.

    Why by hand: autograd would differentiate each of the K steps' matrix products on its own,
    computing the recurrent weights' gradient as K products with a 20-sample inner dimension
    (a quarter of the machine's GEMM speed) plus K accumulations. Back-propagation through
    time collects the K steps' gate gradients first and forms each weight gradient as one
    product over all steps. Inputs: x (M, K, B, in) time-major, w_ih (M, 4H, in),
    w_hh (M, 4H, H), b_ih, b_hh (M, 4H); output: every step's hidden state (M, K, B, H),
    starting from h = c = 0 (as the extractor's ``nn.LSTM``).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, w_ih: torch.Tensor, w_hh: torch.Tensor,
                b_ih: torch.Tensor, b_hh: torch.Tensor) -> torch.Tensor:
        M, K, B, _ = x.shape
        H = w_hh.shape[2]
        proj = _linear(x.reshape(M, K * B, -1), w_ih, b_ih).view(M, K, B, 4 * H)
        w_hh_t = w_hh.transpose(1, 2)
        b_hh_1 = b_hh.unsqueeze(1)
        acts = x.new_empty(M, K, B, 4 * H)  # σ(i), σ(f), tanh(g), σ(o)
        cs = x.new_empty(M, K, B, H)
        hs = x.new_empty(M, K, B, H)
        for t in range(K):
            # step 0 starts from h = c = 0: W_hh h = 0 exactly, so it is not computed
            gates = (proj[:, 0] + b_hh_1 if t == 0
                     else proj[:, t] + torch.baddbmm(b_hh_1, hs[:, t - 1], w_hh_t))
            a = acts[:, t]
            torch.sigmoid(gates, out=a)
            torch.tanh(gates[..., 2 * H:3 * H], out=a[..., 2 * H:3 * H])
            i, f, g, o = a[..., :H], a[..., H:2 * H], a[..., 2 * H:3 * H], a[..., 3 * H:]
            if t == 0:
                torch.mul(i, g, out=cs[:, 0])
            else:
                torch.addcmul(f * cs[:, t - 1], i, g, out=cs[:, t])
            torch.mul(o, torch.tanh(cs[:, t]), out=hs[:, t])
        ctx.save_for_backward(x, w_ih, w_hh, acts, cs, hs)
        return hs

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_hs: torch.Tensor):  # type: ignore[override]
        x, w_ih, w_hh, acts, cs, hs = ctx.saved_tensors
        M, K, B, _ = x.shape
        H = w_hh.shape[2]
        d_gates = x.new_empty(M, K, B, 4 * H)
        dh = torch.zeros_like(hs[:, 0])
        dc = torch.zeros_like(cs[:, 0])
        for t in reversed(range(K)):
            a = acts[:, t]
            i, f, g, o = a[..., :H], a[..., H:2 * H], a[..., 2 * H:3 * H], a[..., 3 * H:]
            dh = dh + d_hs[:, t]
            tc = torch.tanh(cs[:, t])
            dc = dc + dh * o * (1 - tc * tc)
            dg_out = d_gates[:, t]
            torch.mul(dc * g, i * (1 - i), out=dg_out[..., :H])
            if t > 0:
                torch.mul(dc * cs[:, t - 1], f * (1 - f), out=dg_out[..., H:2 * H])
            else:
                dg_out[..., H:2 * H].zero_()
            torch.mul(dc * i, 1 - g * g, out=dg_out[..., 2 * H:3 * H])
            torch.mul(dh * tc, o * (1 - o), out=dg_out[..., 3 * H:])
            if t > 0:
                dh = torch.bmm(dg_out, w_hh)
                dc = dc * f
        flat_dg = d_gates.view(M, K * B, 4 * H)
        d_x = torch.bmm(flat_dg, w_ih).view_as(x) if ctx.needs_input_grad[0] else None
        d_w_ih = torch.bmm(flat_dg.transpose(1, 2), x.reshape(M, K * B, -1))
        # W_hh met h_{t-1} at steps 1..K-1: one product over those steps
        d_w_hh = torch.bmm(d_gates[:, 1:].reshape(M, (K - 1) * B, 4 * H).transpose(1, 2),
                           hs[:, :-1].reshape(M, (K - 1) * B, H))
        d_b = flat_dg.sum(1)
        return d_x, d_w_ih, d_w_hh, d_b, d_b.clone()
