"""Probabilistic ensemble of dynamics and reward models (PETS/MBPO family), as used by POMP.

Each member predicts a diagonal Gaussian over ``[reward, next_obs - obs]`` given ``[obs, action]``.
All members live in stacked weight tensors, so the whole ensemble (or any subset of members) is one
batched matmul per layer (``torch.baddbmm``): there is no Python loop over members.

Paper / authors' code facts matched here (see ``docs/design.md``): 7 members, 5 elites, 4 hidden layers of
200 SiLU units, Gaussian NLL with learned, soft-clamped log-variance bounds, per-layer weight decay
(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), Adam with lr 1e-3, batch 256, inputs and targets standardised with
statistics refit at each retrain, 20% holdout capped at 5000, MBPO early stopping (stop after 5 epochs
without a >1% relative holdout improvement of any member, restore each member's best snapshot) and elites
chosen by holdout MSE.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

logger = logging.getLogger(__name__)

DEFAULT_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)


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


@dataclass
class EnsembleFitInfo:
    """What one call of :meth:`ProbabilisticEnsemble.fit` did (logged under ``model/``)."""

    epochs: int = 0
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
    :param weight_decays: One L2 coefficient per layer (hidden layers then output layer); ``None`` uses the
        authors' values (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4) for 4 hidden layers, else a linear spread of that range.
    :param learning_rate: Adam learning rate used by :meth:`fit`.
    :param batch_size: Minibatch size used by :meth:`fit`.
    :param holdout_ratio: Fraction of the data kept out for early stopping and elite selection.
    :param max_holdout: Cap on the holdout size (MBPO: 5000).
    :param max_epochs_since_update: Early stopping patience in epochs (MBPO: 5).
    :param improvement_threshold: Relative holdout improvement that counts as progress (MBPO: 1%).
    :param max_epochs: Hard cap on epochs per fit (``None``: no cap).
    :param logvar_bound_coef: Coefficient of the penalty on the learned log-variance bounds.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_members: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        activation_fn: type[nn.Module] = nn.SiLU,
        weight_decays: Sequence[float] | None = None,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        max_epochs_since_update: int = 5,
        improvement_threshold: float = 0.01,
        max_epochs: int | None = None,
        logvar_bound_coef: float = 0.01,
    ) -> None:
        super().__init__()
        if not 1 <= n_elites <= n_members:
            raise ValueError(f"n_elites must be in [1, n_members={n_members}], got {n_elites}.")
        if not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1), got {holdout_ratio}.")
        hidden_sizes = list(hidden_sizes)
        if weight_decays is None:
            # The paper's per-layer values for 4 hidden layers, otherwise the same range spread over the layers.
            n_layers = len(hidden_sizes) + 1
            weight_decays = DEFAULT_WEIGHT_DECAYS if n_layers == 5 else np.linspace(2.5e-5, 1e-4, n_layers).tolist()
        if len(weight_decays) != len(hidden_sizes) + 1:
            raise ValueError(
                f"weight_decays needs one value per layer ({len(hidden_sizes) + 1} for hidden_sizes={hidden_sizes}),"
                f" got {len(weight_decays)}."
            )
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.n_members = n_members
        self.n_elites = n_elites
        self.input_dim = obs_dim + action_dim
        self.output_dim = obs_dim + 1  # [reward, delta_obs]
        self.weight_decays = tuple(float(w) for w in weight_decays)
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.holdout_ratio = holdout_ratio
        self.max_holdout = max_holdout
        self.max_epochs_since_update = max_epochs_since_update
        self.improvement_threshold = improvement_threshold
        self.max_epochs = max_epochs
        self.logvar_bound_coef = logvar_bound_coef

        sizes = [self.input_dim, *hidden_sizes]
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
        self.optimizer = th.optim.Adam(self.parameters(), lr=learning_rate, fused=True)

    # ------------------------------------------------------------------ forward
    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has run at least once (planning and rollouts need a fitted model)."""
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

    def _denormalize(self, mean: th.Tensor, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Standardised ``[reward, delta_obs]`` -> ``(next_obs, reward)``."""
        return _to_step(mean * self.target_std + self.target_mean, obs)

    def predict_all(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Predict with every member on the same inputs.

        :param obs: ``[N, obs_dim]``.
        :param actions: ``[N, action_dim]``.
        :return: ``next_obs [E, N, obs_dim]``, ``reward [E, N]`` (means) and the standardised log-variance.
        """
        x = self._normalize_inputs(obs, actions).unsqueeze(0).expand(self.n_members, -1, -1)
        mean, logvar = self(x)
        next_obs, reward = self._denormalize(mean, obs.unsqueeze(0))
        return next_obs, reward, logvar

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

    def step_member(
        self, obs: th.Tensor, actions: th.Tensor, member: int, sample: bool = False
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Differentiable prediction of one chosen member.

        :param obs: ``[N, obs_dim]``.
        :param actions: ``[N, action_dim]``.
        :param member: Member index in ``[0, n_members)``.
        :param sample: Sample from the member's Gaussian (reparameterised) instead of returning its mean.
        :return: ``next_obs [N, obs_dim]`` and ``reward [N]``.
        """
        members = th.tensor([member], device=obs.device)
        mean, logvar = self(self._normalize_inputs(obs, actions).unsqueeze(0), members)
        if sample:
            mean = mean + th.randn_like(mean) * th.exp(0.5 * logvar)
        return self._denormalize(mean[0], obs)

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

    # ------------------------------------------------------------------ training
    def _decayed_weights(self) -> list[nn.Parameter]:
        """The weight matrices under weight decay, one per layer, in the order of ``weight_decays``."""
        return [layer.weight for layer in [*self.hidden_layers, self.output_layer]]

    def _weight_decay_loss(self) -> th.Tensor:
        """The per-layer L2 term ``sum_l wd_l / 2 ||W_l||^2`` (its value; :meth:`_add_weight_decay_grads` adds
        its gradient)."""
        return sum(0.5 * wd * w.detach().pow(2).sum() for wd, w in zip(self.weight_decays, self._decayed_weights()))

    @th.no_grad()
    def _add_weight_decay_grads(self) -> None:
        """``grad W_l += wd_l W_l``: the gradient of the L2 term, added in two fused ops after ``backward``
        instead of building the term into every minibatch's graph (the same update, 5-7% less time per batch)."""
        weights = self._decayed_weights()
        th._foreach_add_([w.grad for w in weights], th._foreach_mul(weights, list(self.weight_decays)))

    def gaussian_nll(self, mean: th.Tensor, logvar: th.Tensor, target: th.Tensor) -> th.Tensor:
        """Per-member Gaussian negative log-likelihood (up to a constant), averaged over samples and dims."""
        inv_var = th.exp(-logvar)
        return (((mean - target) ** 2) * inv_var + logvar).mean(dim=(1, 2))

    def _fit_normalizers(self, inputs: th.Tensor, targets: th.Tensor) -> None:
        self.input_mean.copy_(inputs.mean(0))
        self.input_std.copy_(inputs.std(0).clamp_min(1e-6) if inputs.shape[0] > 1 else th.ones_like(self.input_std))
        self.target_mean.copy_(targets.mean(0))
        self.target_std.copy_(targets.std(0).clamp_min(1e-6) if targets.shape[0] > 1 else th.ones_like(self.target_std))

    @th.no_grad()
    def holdout_errors(self, inputs: th.Tensor, targets: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Per-member holdout NLL and MSE on standardised inputs and targets (``[E]`` each)."""
        x = inputs.unsqueeze(0).expand(self.n_members, -1, -1)
        mean, logvar = self(x)
        target = targets.unsqueeze(0)
        return self.gaussian_nll(mean, logvar, target), ((mean - target) ** 2).mean(dim=(1, 2))

    def _snapshot(self) -> dict[str, th.Tensor]:
        return {k: v.detach().clone() for k, v in self.named_parameters()}

    @th.no_grad()
    def _restore_members(self, snapshot: dict[str, th.Tensor], members: th.Tensor) -> None:
        """Copy the snapshot's weights of the given members (a bool mask ``[E]``) back into the model."""
        for name, param in self.named_parameters():
            if param.shape[0] == self.n_members:
                param.copy_(th.where(members.view(-1, *([1] * (param.dim() - 1))), snapshot[name], param))

    @th.no_grad()
    def _restore_all(self, snapshot: dict[str, th.Tensor]) -> None:
        for name, param in self.named_parameters():
            param.copy_(snapshot[name])

    def fit(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        next_obs: th.Tensor,
        generator: th.Generator | None = None,
        epoch_callback: Callable[[int, float], None] | None = None,
    ) -> EnsembleFitInfo:
        """
        Train the ensemble on real transitions until the MBPO early-stopping rule fires.

        Normalisers are refit on the training split. Each member sees its own random order of the data.
        At the end each member is restored to its best holdout snapshot and the elites are the ``n_elites``
        members with the lowest holdout MSE. If the losses or the final predictions are not finite the
        previous model (weights, normalisers, elites and optimiser state) is kept and
        ``info.improved`` is False with a message saying why; a non-finite holdout loss mid-fit restores the
        best snapshot and the optimiser state from before the fit, or, when no epoch had improved yet, the whole
        previous model (``info.improved`` False). An exception escaping the fit (e.g. a
        ``KeyboardInterrupt``) also restores the previous model and optimiser state before propagating.

        :param obs: ``[N, obs_dim]`` observations.
        :param actions: ``[N, action_dim]`` actions (in the squashed ``[-1, 1]`` space).
        :param rewards: ``[N]`` rewards.
        :param next_obs: ``[N, obs_dim]`` next observations.
        :param generator: Optional torch generator for the split and the minibatch orders.
        :param epoch_callback: Called after every epoch as ``(epoch, mean holdout MSE over members)`` (for a
            progress bar; it costs one host sync per epoch).
        :return: What the fit did.
        """
        # Anything that escapes the fit (Ctrl-C, an error) leaves the previous model and optimiser untouched.
        model_before = {k: v.detach().clone() for k, v in self.state_dict().items()}
        optimizer_before = copy.deepcopy(self.optimizer.state_dict())
        try:
            return self._fit(obs, actions, rewards, next_obs, generator, model_before, optimizer_before, epoch_callback)
        except BaseException:
            self._restore_state(model_before, optimizer_before)
            raise

    def _restore_state(self, model_state: dict[str, th.Tensor], optimizer_state: dict) -> None:
        self.load_state_dict(model_state)
        self.optimizer.load_state_dict(optimizer_state)

    def _fit(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        next_obs: th.Tensor,
        generator: th.Generator | None,
        model_before: dict[str, th.Tensor],
        optimizer_before: dict,
        epoch_callback: Callable[[int, float], None] | None = None,
    ) -> EnsembleFitInfo:
        start = time.perf_counter()
        info = EnsembleFitInfo()
        inputs = th.cat([obs, actions], dim=-1)
        targets = th.cat([rewards.reshape(-1, 1), next_obs - obs], dim=-1)
        finite = th.isfinite(inputs).all(dim=1) & th.isfinite(targets).all(dim=1)
        n_bad = int((~finite).sum())
        if n_bad:
            logger.warning("Ensemble fit: dropped %d transitions with non-finite values (NaN/inf).", n_bad)
            inputs, targets = inputs[finite], targets[finite]
        n = inputs.shape[0]
        if n < 2:
            info.improved = False
            info.message = f"not enough finite transitions to train the model ({n})"
            return info

        device = self.input_mean.device
        perm = th.randperm(n, generator=generator, device="cpu").to(device)
        n_holdout = max(1, min(int(n * self.holdout_ratio), self.max_holdout))
        holdout_idx, train_idx = perm[:n_holdout], perm[n_holdout:]
        if train_idx.numel() == 0:
            train_idx = holdout_idx
        self._fit_normalizers(inputs[train_idx], targets[train_idx])
        norm_in = (inputs - self.input_mean) / self.input_std
        norm_tg = (targets - self.target_mean) / self.target_std
        train_in, train_tg = norm_in[train_idx], norm_tg[train_idx]
        hold_in, hold_tg = norm_in[holdout_idx], norm_tg[holdout_idx]
        n_train = train_in.shape[0]

        best_loss, _ = self.holdout_errors(hold_in, hold_tg)
        best_loss = th.where(th.isfinite(best_loss), best_loss, th.full_like(best_loss, float("inf")))
        best = self._snapshot()
        epochs_since_update, epoch, any_improved = 0, 0, False
        train_loss = th.zeros((), device=device)
        while True:
            order = th.argsort(th.rand(self.n_members, n_train, generator=generator, device="cpu"), dim=1).to(device)
            n_batches = max(1, -(-n_train // self.batch_size))
            epoch_loss = th.zeros((), device=device)
            for b in range(n_batches):
                idx = order[:, b * self.batch_size : (b + 1) * self.batch_size]
                mean, logvar = self(train_in[idx])
                loss = self.gaussian_nll(mean, logvar, train_tg[idx]).sum()
                loss = loss + self.logvar_bound_coef * (self.max_logvar.sum() - self.min_logvar.sum())
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self._add_weight_decay_grads()
                self.optimizer.step()
                epoch_loss = epoch_loss + loss.detach()
            epoch += 1
            train_loss = epoch_loss / n_batches + self._weight_decay_loss()
            hold_loss, hold_epoch_mse = self.holdout_errors(hold_in, hold_tg)
            if epoch_callback is not None:
                epoch_callback(epoch, float(hold_epoch_mse.mean()))
            if not bool(th.isfinite(hold_loss).all()):
                if not any_improved:
                    # Nothing learnt in this fit: the old weights under the new normalisers would be a model
                    # that nobody trained. Keep the previous model whole (weights, normalisers, elites, Adam).
                    self._restore_state(model_before, optimizer_before)
                    info.improved = False
                    info.message = (
                        f"non-finite holdout loss in epoch {epoch} of model training, before any epoch improved: "
                        "kept the previous model"
                    )
                    logger.warning("Ensemble fit: %s. Check the data for huge values and the model lr.", info.message)
                    return info
                self._restore_all(best)
                # The Adam moments may hold NaN/inf now: keep the ones from before this fit.
                self.optimizer.load_state_dict(copy.deepcopy(optimizer_before))
                info.message = "non-finite holdout loss during model training: restored the best snapshot"
                logger.warning("Ensemble fit: %s.", info.message)
                break
            improved = (best_loss - hold_loss) / best_loss.abs().clamp_min(1e-8) > self.improvement_threshold
            if bool(improved.any()):
                any_improved = True
                best_loss = th.where(improved, hold_loss, best_loss)
                fresh = self._snapshot()
                best = {
                    k: th.where(improved.view(-1, *([1] * (v.dim() - 1))), fresh[k], v)
                    if v.shape[0] == self.n_members
                    else fresh[k]
                    for k, v in best.items()
                }
                epochs_since_update = 0
            else:
                epochs_since_update += 1
            if epochs_since_update >= self.max_epochs_since_update:
                break
            if self.max_epochs is not None and epoch >= self.max_epochs:
                break

        self._restore_members(best, th.ones(self.n_members, dtype=th.bool, device=device))
        hold_nll, hold_mse = self.holdout_errors(hold_in, hold_tg)
        if not bool(th.isfinite(hold_mse).all()):
            self._restore_state(model_before, optimizer_before)
            info.improved = False
            info.message = "model training produced non-finite predictions: kept the previous model"
            logger.warning("Ensemble fit: %s. Check rewards/observations for NaN or huge values.", info.message)
            return info
        self.elites.copy_(th.argsort(hold_mse)[: self.n_elites])
        self.n_fits += 1
        mse = hold_mse.cpu().numpy()
        info.epochs = epoch
        info.train_loss = float(train_loss)
        info.holdout_loss = float(hold_nll[self.elites].mean())
        info.holdout_mse = float(np.mean(mse[self.elites.cpu().numpy()]))
        info.holdout_mse_per_member = [float(m) for m in mse]
        info.elites = [int(e) for e in self.elites.cpu()]
        info.n_train = n_train
        info.n_holdout = int(hold_in.shape[0])
        info.seconds = time.perf_counter() - start
        return info
