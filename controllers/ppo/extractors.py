"""Feature extractors of the paper's PPO agents (paper §IV, Fig. 2), as stable-baselines3
``BaseFeaturesExtractor`` subclasses.

Every extractor takes the observation ``(batch, K, F)`` — the last K = 5 state vectors
V_{i-K+1} … V_i of paper eq. (state), oldest first, zero-padded at the trip's start — and
returns a ``(batch, features_dim)`` feature vector. The actor's action mean and the critic's
value are then linear in it (``net_arch=[]`` in :mod:`controllers.ppo.train`), as the paper's
output layer R_t = W_o h_K + b_o.

* :class:`LSTMExtractor` — per-step MLP (paper eq. MLP_proc) on each V, then a 2-layer LSTM,
  hidden 128, dropout 0.1 (paper §V-A); out: the last layer's hidden state h_K.
* :class:`TransformerExtractor` — the same per-step MLP, a learnable class token v_class
  prepended (paper eq. V_t = [v_class, V̂]), a learned positional encoding, 2 encoder layers,
  4 heads, 128-d (paper §V-A); out: the class token's output (the first token of Z_t).
* :class:`MLPExtractor` — an MLP on the flattened window (ablation; not in the paper).

Observation scaling: each of the 14 features is divided by a fixed scale from its definition
(:data:`FEATURE_SCALES`), inside the extractor, as a non-trainable buffer that is saved in the
model's state dict. Why not ``VecNormalize``: its running mean/variance is a second artefact
that has to travel with the model and be frozen at evaluation, it drifts during training (the
policy's input distribution moves under it), it is estimated from few trips in the paper's
data regime (a pool of 100 trips), the zero padding at the trip's start biases it, and models
trained on different settings or seeds would each see differently scaled inputs. The physical
scales are known a priori, identical for every model, and make a saved model self-contained.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from envs.gym.record import STATE_FIELDS

#: Scale of each state-vector feature (paper eq. state), in the feature's unit. The feature is
#: divided by it, so typical values land in about [0, 2]. Sources: wrist motion — the wake
#: threshold 2 m/s² (paper §V-A); counts (acceleration cycles, turn signals, intersections per
#: 300 m section) — 5; steering-wheel angle — π rad (half a turn); speeds — 20 m/s (the
#: Town07-like map's top limit is 40 mph ≈ 17.9 m/s, docs/model.md).
FEATURE_SCALES: dict[str, float] = {
    "m_max_mps2": 2.0,
    "m_avg_mps2": 2.0,
    "n_acc": 5.0,
    "n_trn": 5.0,
    "w_max_rad": math.pi,
    "s_avg_mps": 20.0,
    "s_lmt_mps": 20.0,
    "n_lt": 5.0,
    "n_rt": 5.0,
    "n_st": 5.0,
    "s_lmt_next_mps": 20.0,
    "n_lt_next": 5.0,
    "n_rt_next": 5.0,
    "n_st_next": 5.0,
}

#: Hidden width of the per-step MLP, LSTM and Transformer (paper §V-A: hidden 128, 128-d).
HIDDEN = 128


def feature_scales(fields: tuple[str, ...] = STATE_FIELDS) -> np.ndarray:
    """The scale of each field in ``fields`` (float32, in order); KeyError names unknown ones."""
    missing = [f for f in fields if f not in FEATURE_SCALES]
    if missing:
        raise KeyError(
            f"state fields {missing} have no observation scale in "
            "controllers.ppo.extractors.FEATURE_SCALES; add one from the feature's definition"
        )
    return np.array([FEATURE_SCALES[f] for f in fields], dtype=np.float32)


def _window_shape(observation_space: gym.spaces.Space) -> tuple[int, int]:
    """(K, F) of a window observation space; ValueError if it is not a 2-d Box."""
    if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 2:
        raise ValueError(
            f"observation space {observation_space}: expected a Box of shape (K, F) "
            "(the last K state vectors)"
        )
    k, f = observation_space.shape
    if f != len(STATE_FIELDS):
        raise ValueError(
            f"observation space shape {observation_space.shape}: expected F = "
            f"{len(STATE_FIELDS)} features per state vector (envs.gym.record.STATE_FIELDS), "
            f"found {f}"
        )
    return int(k), int(f)


class _ScaledWindow(BaseFeaturesExtractor):
    """Base: holds the fixed per-feature scale buffer and applies it (``obs / scale``)."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int) -> None:
        super().__init__(observation_space, features_dim)
        self.window, self.n_features = _window_shape(observation_space)
        # persistent buffer: saved in the state dict, never trained
        self.register_buffer("obs_scale", torch.from_numpy(feature_scales()), persistent=True)

    def scale(self, observations: torch.Tensor) -> torch.Tensor:
        """(batch, K, F) observations divided by the fixed feature scales (dimensionless)."""
        return observations.reshape(-1, self.window, self.n_features) / self.obs_scale


def step_mlp(n_in: int, width: int, layers: int) -> nn.Sequential:
    """Per-step MLP of paper eq. (MLP_proc): ``layers`` × (Linear → ReLU), applied to each V."""
    if layers < 1:
        raise ValueError(f"mlp_layers = {layers}: must be >= 1")
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [nn.Linear(n_in if i == 0 else width, width), nn.ReLU()]
    return nn.Sequential(*mods)


class LSTMExtractor(_ScaledWindow):
    """Per-step MLP (eq. MLP_proc) → LSTM over the K steps in time order → h_K (paper §IV).

    Args:
        observation_space: Box (K, 14).
        hidden: LSTM hidden size = features_dim (paper: 128).
        lstm_layers: stacked LSTM layers (paper: 2).
        dropout: dropout between LSTM layers (paper: 0.1); active only in training mode.
        mlp_layers: layers of the per-step MLP (the paper does not say; 2).
    """

    def __init__(self, observation_space: gym.spaces.Box, hidden: int = HIDDEN,
                 lstm_layers: int = 2, dropout: float = 0.1, mlp_layers: int = 2) -> None:
        super().__init__(observation_space, features_dim=hidden)
        self.mlp = step_mlp(self.n_features, hidden, mlp_layers)
        self.lstm = nn.LSTM(hidden, hidden, num_layers=lstm_layers, batch_first=True,
                            dropout=dropout if lstm_layers > 1 else 0.0)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = self.mlp(self.scale(observations))  # (B, K, H): V^L_{i-K+t}, t = 1..K
        _, (h_n, _) = self.lstm(x)  # h_n: (layers, B, H)
        return h_n[-1]  # last layer's hidden state after step K


class TransformerExtractor(_ScaledWindow):
    """Per-step MLP → [v_class, V̂] + learned positions → Transformer encoder → Z_t[0].

    Args:
        observation_space: Box (K, 14).
        d_model: embedding width = features_dim (paper: 128).
        n_heads: attention heads (paper: 4).
        n_layers: encoder layers (paper: 2).
        dim_feedforward: encoder feed-forward width (the paper does not say; 4·d = 512).
        dropout: encoder dropout (PyTorch's default 0.1), active only in training mode.
        mlp_layers: layers of the per-step MLP (the paper does not say; 2).
        output_scale: factor on the output features (1: the paper's network; no parameter).

    Pre-norm encoder layers (``norm_first``) with a final LayerNorm, for stable training from
    scratch with the paper's small batches; the class token and positions start at N(0, 0.02²).
    """

    def __init__(self, observation_space: gym.spaces.Box, d_model: int = HIDDEN,
                 n_heads: int = 4, n_layers: int = 2, dim_feedforward: int = 4 * HIDDEN,
                 dropout: float = 0.1, mlp_layers: int = 2, output_scale: float = 1.0) -> None:
        super().__init__(observation_space, features_dim=d_model)
        self.output_scale = float(output_scale)
        if d_model % n_heads:
            raise ValueError(f"d_model = {d_model} must be divisible by n_heads = {n_heads}")
        self.mlp = step_mlp(self.n_features, d_model, mlp_layers)
        self.class_token = nn.Parameter(torch.randn(1, 1, d_model) * 0.02)
        self.pos_embedding = nn.Parameter(torch.randn(1, self.window + 1, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, n_heads, dim_feedforward=dim_feedforward,
                                           dropout=dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, norm=nn.LayerNorm(d_model),
                                             enable_nested_tensor=False)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = self.mlp(self.scale(observations))  # (B, K, d)
        cls = self.class_token.expand(x.shape[0], -1, -1)
        z = self.encoder(torch.cat([cls, x], dim=1) + self.pos_embedding)  # (B, K+1, d)
        out = z[:, 0]  # the class token's output: O_i^final
        return out if self.output_scale == 1.0 else out * self.output_scale


class MLPExtractor(_ScaledWindow):
    """MLP on the flattened, scaled window (K·14 → 128 → 128, ReLU); the ablation baseline."""

    def __init__(self, observation_space: gym.spaces.Box, hidden: int = HIDDEN,
                 layers: int = 2) -> None:
        super().__init__(observation_space, features_dim=hidden)
        self.net = step_mlp(self.window * self.n_features, hidden, layers)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net(self.scale(observations).flatten(1))


#: policy kind → extractor class
EXTRACTORS: dict[str, type[_ScaledWindow]] = {
    "lstm": LSTMExtractor,
    "transformer": TransformerExtractor,
    "mlp": MLPExtractor,
}
