"""Networks shared by BEAR, CBEAR and HybridBEAR.

- ``QEnsemble``: ``n_critics`` Q-networks evaluated in one batched forward (no Python loop over critics).
- ``TanhGaussianActor``: the tanh-squashed Gaussian policy; exposes pre-tanh samples for BEAR's MMD.
- ``BehaviorVAE``: BEAR's conditional VAE behavior model (Kumar et al. 2019, 750-750, latent 2·|A|).
- ``PairwiseClassifier``: CBEAR's classifier C_φ(s, a1, a2) (paper Definition 1, §4.2), antisymmetric by
  construction.

Each network has a ``members`` attribute (``common/members.py``): ``SINGLE`` for a model's own networks; the stacked
copies that train K seeds together (``common/stacking.py``) share one :class:`Members`, which their random draws and
row layout follow.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_cbear.common.members import SINGLE, Members


def mlp(in_dim: int, hidden: list[int], out_dim: int, activation: type[nn.ReLU] = nn.ReLU) -> nn.Sequential:
    """A plain MLP ``in_dim -> hidden... -> out_dim`` with ReLU between layers (paper §5.1 uses ReLU)."""
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        # In place: a Linear's backward does not need its own output, so ReLU may overwrite it (one buffer less).
        layers += [nn.Linear(last, width), activation(inplace=True)]
        last = width
    layers.append(nn.Linear(last, out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """``n_members`` independent linear layers applied as one ``baddbmm``.

    Weights are stored as (n_members, in, out) so every member's GEMM runs in one kernel call; each member is
    initialized exactly as ``nn.Linear`` would be (Kaiming-uniform weights, uniform bias), so an ensemble of
    one matches a plain MLP's initial distribution.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.n_members, self.in_features, self.out_features = n_members, in_features, out_features
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        for member in range(n_members):
            # nn.Linear's default: kaiming_uniform_(a=sqrt(5)) on (out, in), i.e. U(-1/sqrt(in), 1/sqrt(in)).
            nn.init.uniform_(self.weight[member], -bound, bound)
            nn.init.uniform_(self.bias[member], -bound, bound)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: (n_members, B, in) or (B, in) shared by all members. :return: (n_members, B, out)."""
        if x.dim() == 2:
            # Shared input as a stride-0 batch: no copy of x, and the output comes out contiguous (n, B, out) with the
            # bias fused. (One (B, in) x (in, n·out) GEMM would need a transposed, strided output, which made every
            # later elementwise op and ReLU backward run on a strided layout: slower in the profile.)
            x = x.unsqueeze(0).expand(self.n_members, -1, -1)
        return th.baddbmm(self.bias, x, self.weight)


class QEnsemble(nn.Module):
    """``n_critics`` Q(s, a) networks computed together.

    :param obs_dim: observation size
    :param action_dim: action size
    :param n_critics: ensemble size (BEAR and the paper use 2)
    :param hidden: hidden widths ([256, 256] in the paper, §5.1)
    """

    members: Members = SINGLE

    def __init__(self, obs_dim: int, action_dim: int, n_critics: int = 2, hidden: list[int] | None = None) -> None:
        super().__init__()
        hidden = [256, 256] if hidden is None else hidden
        self.n_critics = n_critics
        dims = [obs_dim + action_dim, *hidden, 1]
        self.layers = nn.ModuleList(EnsembleLinear(n_critics, a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Q-values of shape (n_critics, B)."""
        x = th.cat([obs, actions], dim=-1)
        k = self.members.count
        if k > 1:
            # K stacked members, K·C layers: member k's rows go to its own C critics.
            rows = x.shape[0] // k
            x = x.view(k, 1, rows, -1).expand(k, self.n_critics, rows, x.shape[-1]).reshape(k * self.n_critics, rows, -1)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x, inplace=True)  # safe: baddbmm's backward needs its inputs, not its output
        x = x.squeeze(-1)
        if k > 1:  # (K·C, N) -> (C, K·N): critic j's values of every member's rows, member blocks in order
            x = x.view(k, self.n_critics, -1).transpose(0, 1).reshape(self.n_critics, -1)
        return x

    def member(self, index: int, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q-values of one critic of the ensemble only (TD3's actor reads Q1 alone), at 1/n_critics of the cost.

        :return: shape (B,)
        """
        x = th.cat([obs, actions], dim=-1)
        k = self.members.count
        if k > 1:  # critic ``index`` of each of the K stacked members, on its own rows
            x = x.view(k, -1, x.shape[-1])
            for i, layer in enumerate(self.layers):
                weight = layer.weight.view(k, self.n_critics, *layer.weight.shape[1:])[:, index]
                bias = layer.bias.view(k, self.n_critics, *layer.bias.shape[1:])[:, index]
                x = th.baddbmm(bias, x, weight)
                if i < len(self.layers) - 1:
                    x = F.relu(x, inplace=True)
            return x.reshape(-1)
        for i, layer in enumerate(self.layers):
            x = th.addmm(layer.bias[index], x, layer.weight[index])
            if i < len(self.layers) - 1:
                x = F.relu(x, inplace=True)
        return x.squeeze(-1)


class TanhGaussianActor(nn.Module):
    """π_ψ(a|s): a Gaussian squashed by tanh into [-1, 1] (SB3's action convention).

    :param obs_dim: observation size
    :param action_dim: action size
    :param hidden: hidden widths ([256, 256], paper §5.1)
    :param log_std_bounds: clamp of the log standard deviation (SAC's (-20, 2); BEAR's authors use the same)
    """

    members: Members = SINGLE

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: list[int] | None = None,
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
    ) -> None:
        super().__init__()
        hidden = [256, 256] if hidden is None else hidden
        self.action_dim = action_dim
        self.log_std_bounds = log_std_bounds
        self.trunk = mlp(obs_dim, hidden[:-1], hidden[-1]) if len(hidden) > 1 else nn.Linear(obs_dim, hidden[0])
        # One head for mean and log-std: one GEMM instead of two.
        self.head = nn.Linear(hidden[-1], 2 * action_dim)

    def _mean_log_std(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = self.head(F.relu(self.trunk(obs), inplace=True)).chunk(2, dim=-1)
        return mean, log_std.clamp(*self.log_std_bounds)

    def action(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """An action in [-1, 1]: tanh of the mean when deterministic, a sample otherwise."""
        mean, log_std = self._mean_log_std(obs)
        if deterministic:
            return th.tanh(mean)
        return th.tanh(mean + log_std.exp() * self.members.randn_like(mean))

    def sample(
        self, obs: th.Tensor, n_samples: int | None = None, generator: th.Generator | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Reparameterized samples.

        :param obs: (B, obs_dim)
        :param n_samples: None for one sample per state, else N samples per state
        :param generator: the noise's generator (None: torch's global one)
        :return: (actions, pre_tanh_actions, log_prob): (B, A), (B, A), (B,) or (B, N, A), (B, N, A), (B, N)
        """
        mean, log_std = self._mean_log_std(obs)
        if n_samples is not None:
            mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
            shape = (obs.shape[0], n_samples, self.action_dim)
            if generator is not None:
                noise = th.randn(shape, device=obs.device, dtype=obs.dtype, generator=generator)
            else:
                noise = self.members.randn(shape, device=obs.device, dtype=obs.dtype)
        elif generator is not None:
            noise = th.randn(mean.shape, device=obs.device, dtype=obs.dtype, generator=generator)
        else:
            noise = self.members.randn_like(mean)
        return squashed_sample(mean, log_std, noise)

    def mean_log_std(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The pre-tanh Gaussian's mean and (clamped) log standard deviation, (B, A) each."""
        return self._mean_log_std(obs)


def squashed_sample(mean: th.Tensor, log_std: th.Tensor, noise: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """tanh(mean + std·noise) with its pre-tanh value and log-density. :return: (actions, pre_tanh, log_prob)"""
    pre_tanh = mean + log_std.exp() * noise
    actions = th.tanh(pre_tanh)
    # log N(pre_tanh; mean, std) minus the tanh Jacobian, written in the numerically stable form
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) so actions at exactly ±1 never give -inf.
    gaussian_log_prob = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return actions, pre_tanh, (gaussian_log_prob - log_det).sum(-1)


def squashed_log_prob(mean: th.Tensor, log_std: th.Tensor, actions: th.Tensor, boundary: float = 1e-4) -> th.Tensor:
    """log of the tanh-squashed Gaussian's density at ``actions`` in [-1, 1]. :return: (B,)

    Actions are clamped to ±(1 − ``boundary``) before atanh: a dataset action at exactly ±1 would otherwise have an
    infinite pre-tanh value (atanh(1 − 1e-4) ≈ 4.95, past where tanh saturates anyway).
    """
    clamped = actions.clamp(-1.0 + boundary, 1.0 - boundary)
    z = (th.atanh(clamped) - mean) / log_std.exp()
    gaussian_log_prob = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = th.log1p(-clamped.pow(2))  # the tanh Jacobian; constant in the actor's weights
    return (gaussian_log_prob - log_det).sum(-1)


class BehaviorVAE(nn.Module):
    """BEAR's conditional VAE of the behavior policy (authors' algos.py; ``docs/bear-reference.md``).

    Encoder (s, a) -> 750 -> 750 -> (μ, log σ), log σ clamped to (-4, 15); decoder (s, z) -> 750 -> 750 -> a.
    Latent size 2·|A|. At sampling time z ~ N(0, 1) clamped to ±0.5, as the authors do, so samples stay near the
    data's modes.

    :param obs_dim: observation size
    :param action_dim: action size
    :param hidden: encoder and decoder widths ([750, 750])
    :param latent_dim: latent size (default 2·action_dim)
    """

    members: Members = SINGLE

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int] | None = None, latent_dim: int | None = None) -> None:
        super().__init__()
        hidden = [750, 750] if hidden is None else hidden
        self.latent_dim = 2 * action_dim if latent_dim is None else latent_dim
        self.encoder = mlp(obs_dim + action_dim, hidden, 2 * self.latent_dim)
        self.decoder = mlp(obs_dim + self.latent_dim, hidden, action_dim)

    def loss(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Reconstruction MSE + 0.5·KL(q(z|s,a) || N(0, I)), the authors' VAE objective."""
        mean, log_std = self.encoder(th.cat([obs, actions], -1)).chunk(2, -1)
        log_std = log_std.clamp(-4.0, 15.0)
        std = log_std.exp()
        z = mean + std * self.members.randn_like(std)
        reconstruction = th.tanh(self.decoder(th.cat([obs, z], -1)))
        mean_of = self.members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        kl = -0.5 * mean_of(1.0 + 2.0 * log_std - mean.pow(2) - std.pow(2))
        return mean_of((reconstruction - actions).pow(2)) + 0.5 * kl

    def sample_pre_tanh(self, obs: th.Tensor, n_samples: int) -> th.Tensor:
        """N decoded behavior actions per state, before tanh (BEAR's MMD compares pre-tanh actions).

        :return: (B, N, action_dim)
        """
        batch = obs.shape[0]
        z = self.members.randn((batch * n_samples, self.latent_dim), device=obs.device, dtype=obs.dtype).clamp(-0.5, 0.5)
        repeated = obs.repeat_interleave(n_samples, dim=0)
        return self.decoder(th.cat([repeated, z], -1)).view(batch, n_samples, -1)


class PairwiseClassifier(nn.Module):
    """C_φ(s, a1, a2) ≈ P(Q(s, a1) > Q(s, a2)) (paper Definition 1, Eq. 1).

    The paper calls it a "symmetric pairwise classifier" (§4.1, §4.5) and asks for anti-symmetry (§3.2). We build
    that in rather than hope training finds it: with a score network f (MLP [256, 256, 128], §5.1),

        C(s, a1, a2) = σ(f(s, a1, a2) − f(s, a2, a1)),

    so C(s, a1, a2) + C(s, a2, a1) = 1 and C(s, a, a) = 0.5 exactly, for any weights.

    :param obs_dim: observation size
    :param action_dim: action size
    :param hidden: widths of f ([256, 256, 128], paper §5.1)
    """

    members: Members = SINGLE

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int] | None = None) -> None:
        super().__init__()
        hidden = [256, 256, 128] if hidden is None else hidden
        self.score = mlp(obs_dim + 2 * action_dim, hidden, 1)

    def logits(self, obs: th.Tensor, a1: th.Tensor, a2: th.Tensor) -> th.Tensor:
        """f(s, a1, a2) − f(s, a2, a1), both orderings in one forward of 2B rows. :return: (B,)"""
        both = self.members.rows_cat([th.cat([obs, a1, a2], -1), th.cat([obs, a2, a1], -1)])
        forward, backward = self.members.rows_chunk(self.score(both).squeeze(-1), 2)
        return forward - backward

    def prob(self, obs: th.Tensor, a1: th.Tensor, a2: th.Tensor) -> th.Tensor:
        """C(s, a1, a2) ∈ (0, 1). :return: (B,)"""
        return th.sigmoid(self.logits(obs, a1, a2))
