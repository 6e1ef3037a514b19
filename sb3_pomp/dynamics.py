"""Probabilistic ensemble of dynamics and reward models (PETS/MBPO family), as used by POMP.

Each member predicts a diagonal Gaussian over ``[reward, next_obs - obs]`` given ``[obs, action]``.
All members live in stacked weight tensors, so the whole ensemble (or any subset of members) is one
batched matmul per layer (``torch.baddbmm``): there is no Python loop over members.

This module holds the model only; :class:`sb3_pomp.model_trainer.EnsembleTrainer` fits it (optimiser, loss,
early stopping, elite selection). Paper / authors' code facts matched here (see ``docs/design.md``): 7 members,
5 elites, 4 hidden layers of 200 SiLU units, a Gaussian head with learned, soft-clamped log-variance bounds,
inputs and targets standardised (the statistics travel in the state dict).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import NamedTuple

import torch as th
from torch import nn
from torch.nn import functional as F


class EnsembleLinear(nn.Module):
    """A linear layer holding one weight matrix per ensemble member.

    :param n_members: Number of ensemble members.
    :param in_features: Input size.
    :param out_features: Output size.
    :param init: ``"trunc_normal"`` (std ``1 / (2 sqrt(fan_in))``, the PETS/MBPO model init) or ``"uniform"``
        (``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` for weights and biases, the ``nn.Linear`` default).
    """

    def __init__(self, n_members: int, in_features: int, out_features: int, init: str = "trunc_normal") -> None:
        super().__init__()
        self.n_members = n_members
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.zeros(n_members, 1, out_features))
        if init == "trunc_normal":
            nn.init.trunc_normal_(self.weight, std=1.0 / (2.0 * math.sqrt(in_features)))
        elif init == "uniform":
            bound = 1.0 / math.sqrt(in_features)
            nn.init.uniform_(self.weight, -bound, bound)
            nn.init.uniform_(self.bias, -bound, bound)
        else:
            raise ValueError(f"Unknown init {init!r}: use 'trunc_normal' or 'uniform'.")

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: Inputs of shape ``[M, N, in_features]``.
        :param members: Indices of the ``M`` members to use (all members when ``None``).
        :return: Outputs of shape ``[M, N, out_features]``.
        """
        weight, bias = self.weight, self.bias
        if members is not None:
            weight = weight.index_select(0, members)
            bias = bias.index_select(0, members)
        return th.baddbmm(bias, x, weight)

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleLayerNorm(nn.Module):
    """Layer normalisation of each member's features (over the last dimension), one learned scale and shift per
    member, as ``nn.LayerNorm`` per member.

    :param n_members: Number of ensemble members.
    :param features: Feature size.
    :param eps: Added to the variance, as ``nn.LayerNorm``'s.
    """

    def __init__(self, n_members: int, features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.features, self.eps = features, eps
        self.weight = nn.Parameter(th.ones(n_members, 1, features))
        self.bias = nn.Parameter(th.zeros(n_members, 1, features))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        :param x: ``[M, N, features]``.
        :return: ``[M, N, features]``, each row normalised, then scaled and shifted by its member's parameters.
        """
        return th.addcmul(self.bias, nn.functional.layer_norm(x, (self.features,), eps=self.eps), self.weight)


@dataclass
class EnsembleFitInfo:
    """What one call of :meth:`sb3_pomp.model_trainer.EnsembleTrainer.fit` did (logged under ``model/``)."""

    epochs: int = 0
    gradient_steps: int = 0
    train_loss: float = float("nan")
    holdout_loss: float = float("nan")
    holdout_mse: float = float("nan")
    holdout_mse_per_member: list[float] = field(default_factory=list)
    elites: list[int] = field(default_factory=list)
    n_train: int = 0
    n_holdout: int = 0
    seconds: float = 0.0
    improved: bool = True
    message: str = ""


def _bound_logvar(logvar: th.Tensor, max_logvar: th.Tensor, min_logvar: th.Tensor) -> th.Tensor:
    """Soft-clamp a log-variance into the learned ``[min_logvar, max_logvar]`` (PETS)."""
    logvar = max_logvar - F.softplus(max_logvar - logvar)
    return min_logvar + F.softplus(logvar - min_logvar)


def _to_step(out: th.Tensor, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``[reward, delta_obs]`` in env units -> ``(next_obs, reward)``."""
    return obs + out[..., 1:], out[..., 0]


class EliteWeights(NamedTuple):
    """
    The elites' weights, gathered (``[n_elites, ...]``) and arranged for fast prediction: the output layer is
    split into its mean head, with the target de-standardisation folded in, and its log-variance head.
    """

    hidden: list[tuple[th.Tensor, th.Tensor]]
    mean_weight: th.Tensor
    mean_bias: th.Tensor
    logvar_weight: th.Tensor
    logvar_bias: th.Tensor
    max_logvar: th.Tensor
    min_logvar: th.Tensor
    log_target_std: th.Tensor


class ProbabilisticEnsemble(nn.Module):
    """
    Ensemble of probabilistic MLPs predicting ``[reward, delta_obs]`` from ``[obs, action]``.

    :param obs_dim: Observation size.
    :param action_dim: Action size.
    :param n_members: Number of ensemble members (7 in the paper).
    :param n_elites: Number of elite members used for rollouts and planning (5).
    :param hidden_sizes: Hidden layer sizes (4 x 200).
    :param activation_fn: Hidden activation (SiLU, a.k.a. swish).
    :param standardize_targets: Standardise the targets ``[reward, delta_obs]`` with the data's statistics at every
        fit (the authors' POMP code; default). ``False``: raw targets, as MBPO's ``bnn.py`` (its scaler acts on the
        inputs only): the NLL, the holdout MSE that picks the elites and the log-variance bounds are then in raw
        units, so the high-variance dimensions (Hopper's velocity deltas) weigh the most.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_members: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        activation_fn: type[nn.Module] = nn.SiLU,
        standardize_targets: bool = True,
    ) -> None:
        super().__init__()
        if not 1 <= n_elites <= n_members:
            raise ValueError(f"n_elites must be in [1, n_members={n_members}], got {n_elites}.")
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.n_members = n_members
        self.n_elites = n_elites
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.standardize_targets = bool(standardize_targets)
        self.input_dim = obs_dim + action_dim
        self.output_dim = obs_dim + 1  # [reward, delta_obs]

        sizes = [self.input_dim, *self.hidden_sizes]
        self.hidden_layers = nn.ModuleList(EnsembleLinear(n_members, i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.output_layer = EnsembleLinear(n_members, sizes[-1], 2 * self.output_dim)
        self.activation = activation_fn()
        self.max_logvar = nn.Parameter(th.full((1, 1, self.output_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((1, 1, self.output_dim), -10.0))

        # Everything the planner needs after a load travels in the state dict.
        self.register_buffer("input_mean", th.zeros(self.input_dim))
        self.register_buffer("input_std", th.ones(self.input_dim))
        self.register_buffer("target_mean", th.zeros(self.output_dim))
        self.register_buffer("target_std", th.ones(self.output_dim))
        self.register_buffer("elites", th.arange(n_elites, dtype=th.long))
        self.register_buffer("n_fits", th.zeros((), dtype=th.long))
        self._frozen_elites: EliteWeights | None = None

    # ------------------------------------------------------------------ forward
    @property
    def is_fitted(self) -> bool:
        """Whether a fit has succeeded at least once (planning and rollouts need a fitted model)."""
        return bool(self.n_fits > 0)

    def forward(self, inputs: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        Normalised forward pass.

        :param inputs: Standardised inputs ``[M, N, input_dim]``.
        :param members: Members to run (all when ``None``), one per leading slice of ``inputs``.
        :return: Mean and soft-clamped log-variance of the standardised targets, each ``[M, N, output_dim]``.
        """
        x = inputs
        for layer in self.hidden_layers:
            x = self.activation(layer(x, members))
        return self._head(self.output_layer(x, members))

    def _head(self, out: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, logvar = out.split(self.output_dim, dim=-1)
        return mean, _bound_logvar(logvar, self.max_logvar, self.min_logvar)

    def _elite_weights(self) -> EliteWeights:
        """The elites' weights in prediction form (see :class:`EliteWeights`), cached inside :meth:`frozen_elites`."""
        if self._frozen_elites is not None:
            return self._frozen_elites
        return self._gather_elite_weights(detach=False)

    def _gather_elite_weights(self, detach: bool) -> EliteWeights:
        def take(t: th.Tensor) -> th.Tensor:
            t = t.index_select(0, self.elites)
            return t.detach() if detach else t

        hidden = [(take(layer.weight), take(layer.bias)) for layer in self.hidden_layers]
        weight, bias = take(self.output_layer.weight), take(self.output_layer.bias)
        d = self.output_dim
        # (h W + b) * std + mean == h (W * std) + (b * std + mean): the target de-standardisation is folded
        # into the mean head, so predictions come out in env units with no extra elementwise pass.
        mean_weight = weight[..., :d] * self.target_std
        mean_bias = bias[..., :d] * self.target_std + self.target_mean
        max_logvar, min_logvar = self.max_logvar, self.min_logvar
        if detach:
            max_logvar, min_logvar = max_logvar.detach(), min_logvar.detach()
        return EliteWeights(
            hidden=hidden,
            mean_weight=mean_weight,
            mean_bias=mean_bias,
            logvar_weight=weight[..., d:],
            logvar_bias=bias[..., d:],
            max_logvar=max_logvar,
            min_logvar=min_logvar,
            log_target_std=self.target_std.log(),
        )

    def _elite_predict(self, inputs: th.Tensor, sample: bool, gather: th.Tensor | None = None) -> th.Tensor:
        """
        The elites' predictions in env units, ``[reward, delta_obs]``.

        :param inputs: Standardised inputs ``[n_elites, N, input_dim]`` (row ``e`` goes through elite ``e``).
        :param sample: Add reparameterised Gaussian noise (the log-variance head is skipped when False).
        :param gather: Optional flat indices into the ``n_elites * N`` outputs to keep (``[K]``).
        :return: ``[n_elites, N, output_dim]``, or ``[K, output_dim]`` with ``gather``.
        """
        w = self._elite_weights()
        x = inputs
        for weight, bias in w.hidden:
            x = self.activation(th.baddbmm(bias, x, weight))
        mean = th.baddbmm(w.mean_bias, x, w.mean_weight)
        if gather is not None:
            mean = mean.reshape(-1, self.output_dim).index_select(0, gather)
        if not sample:
            return mean
        logvar = _bound_logvar(th.baddbmm(w.logvar_bias, x, w.logvar_weight), w.max_logvar, w.min_logvar)
        if gather is not None:
            logvar = logvar.reshape(-1, self.output_dim).index_select(0, gather)
        # Noise std in env units: exp(logvar / 2) * target_std.
        return mean + th.randn_like(mean) * th.exp(0.5 * logvar + w.log_target_std)

    @contextmanager
    def frozen_elites(self) -> Iterator[None]:
        """
        Within this context the elites' weights are gathered once and detached: predictions stay
        differentiable w.r.t. their inputs but give no gradient to the model, and repeated calls skip the
        per-call gather. Used by the actor loss, model rollouts and planning, where the model is fixed.
        """
        previous = self._frozen_elites
        self._frozen_elites = self._gather_elite_weights(detach=True)
        try:
            yield
        finally:
            self._frozen_elites = previous

    def _normalize_inputs(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return (th.cat([obs, actions], dim=-1) - self.input_mean) / self.input_std

    def step_elite_mean(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Deterministic, differentiable prediction: the mean of the elites' means (used by the planner).

        :param obs: ``[N, obs_dim]``.
        :param actions: ``[N, action_dim]``.
        :return: ``next_obs [N, obs_dim]`` and ``reward [N]``.
        """
        x = self._normalize_inputs(obs, actions).unsqueeze(0).expand(self.n_elites, -1, -1)
        return _to_step(self._elite_predict(x, sample=False).mean(dim=0), obs)

    def step_elite_mean_with_disagreement(
        self, obs: th.Tensor, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        :meth:`step_elite_mean` plus the elites' disagreement, from the same single forward pass.

        The disagreement is the epistemic-uncertainty ("pessimism") signal of MOPO-style methods: with
        ``mu_e`` elite ``e``'s predicted mean of ``[reward, delta_obs]`` and ``sigma`` the targets' std
        (``target_std``), it is ``|| std_e(mu_e / sigma) ||_2``, the norm over output dimensions of the
        (population) standard deviation over elites, in standardised target units so that every dimension
        counts equally whatever its scale. It is 0 when the elites agree and differentiable everywhere
        (a safe square root gives zero gradients where they agree exactly). Use it as the ``dynamics`` of a
        :class:`sb3_pomp.planning.PlanningProblem` with ``uncertainty_coef > 0``.

        :param obs: ``[N, obs_dim]``.
        :param actions: ``[N, action_dim]``.
        :return: ``next_obs [N, obs_dim]`` and ``reward [N]`` (bit-identical to :meth:`step_elite_mean`) and
            ``disagreement [N]`` (``>= 0``).
        """
        x = self._normalize_inputs(obs, actions).unsqueeze(0).expand(self.n_elites, -1, -1)
        means = self._elite_predict(x, sample=False)
        next_obs, reward = _to_step(means.mean(dim=0), obs)
        # ||std_e||_2 = sqrt(sum_d var_d); the square root is kept off 0, where its gradient is infinite.
        variance = (means / self.target_std).var(dim=0, correction=0).sum(dim=-1)
        disagreement = th.where(variance > 0, variance.clamp_min(th.finfo(variance.dtype).tiny).sqrt(), 0.0)
        return next_obs, reward, disagreement

    def step_random_elite(self, obs: th.Tensor, actions: th.Tensor, sample: bool = True) -> tuple[th.Tensor, th.Tensor]:
        """
        Differentiable prediction where each sample goes through its own uniformly random elite.

        The ``N`` samples are scattered into distinct random slots of an ``[n_elites, N // n_elites + 1]``
        grid, one row of slots per elite, so the whole batch costs one member's worth of compute in a
        single batched matmul (instead of running every member on every sample and gathering). Every sample
        sees each elite with probability exactly ``1 / n_elites``; the groups are balanced (sampling without
        replacement of slots), which only lowers the variance of the batch mix.

        :param obs: ``[N, obs_dim]``.
        :param actions: ``[N, action_dim]``.
        :param sample: Sample from the member's Gaussian (reparameterised) instead of returning its mean.
        :return: ``next_obs [N, obs_dim]`` and ``reward [N]``.
        """
        n = obs.shape[0]
        # At least one spare slot (ceil(N / n_elites) unless n_elites divides N): torch.compile's inductor
        # (torch 2.13) crashes on the randperm -> gather pattern when the permutation is not sliced.
        group = n // self.n_elites + 1
        slots = th.randperm(group * self.n_elites, device=obs.device)[:n]
        x = self._normalize_inputs(obs, actions)
        grid = x.new_zeros(group * self.n_elites, self.input_dim).index_copy(0, slots, x)
        return _to_step(self._elite_predict(grid.view(self.n_elites, group, self.input_dim), sample, slots), obs)

    # ------------------------------------------------------------------ state set by a fit
    @th.no_grad()
    def set_normalizers(self, inputs: th.Tensor, targets: th.Tensor) -> None:
        """
        Set the input and target standardisation from data (their mean and std, the std kept off 0; a single
        row leaves the std at 1). Without ``standardize_targets`` the targets keep mean 0 and std 1 (raw).

        :param inputs: Model inputs ``[obs, action]``, ``[N, input_dim]``.
        :param targets: Model targets ``[reward, next_obs - obs]``, ``[N, output_dim]``.
        """
        self.input_mean.copy_(inputs.mean(0))
        self.input_std.copy_(inputs.std(0).clamp_min(1e-6) if inputs.shape[0] > 1 else th.ones_like(self.input_std))
        if not self.standardize_targets:
            return
        self.target_mean.copy_(targets.mean(0))
        self.target_std.copy_(targets.std(0).clamp_min(1e-6) if targets.shape[0] > 1 else th.ones_like(self.target_std))

    @th.no_grad()
    def mark_fitted(self, elites: th.Tensor) -> None:
        """
        Record a successful fit: the new elites, and one more fit in ``n_fits``.

        :param elites: Indices of the ``n_elites`` elite members.
        """
        self.elites.copy_(elites)
        self.n_fits += 1
