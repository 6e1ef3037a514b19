"""
Training of a :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` on real transitions (the model / model-trainer
split of mbrl-lib): the model predicts, the :class:`EnsembleTrainer` owns the optimiser and fits it.

Paper / authors' code facts matched here (see ``docs/design.md``): Gaussian NLL with a penalty on the learned
log-variance bounds, per-layer weight decay (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), Adam with lr 1e-3, batch
256, inputs and targets standardised with statistics refit at each retrain, 20% holdout capped at 5000, MBPO
early stopping (every member's best starts at infinity at each refit, so the first epoch on new data is always
kept; a snapshot is replaced on a >1% relative holdout improvement; stop after more than 5 epochs without one
in any member; restore each member's best snapshot) and elites chosen by holdout MSE; optionally (``bootstrap``) MBPO's
per-member bootstrap resample of the training split. Our departure: the holdout
score of the stopping rule is the Gaussian NLL by default, MBPO's is the MSE of the mean (``holdout_metric``;
``docs/design.md``). Optionally
(``steps_per_fit``, our departure, see ``docs/design.md``) a refit of a fitted model takes a fixed number of
gradient steps on minibatches drawn from the whole buffer, so that its cost does not grow with the buffer.
"""

from __future__ import annotations

import copy
import inspect
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch as th
from torch import nn

from sb3_pomp.buffers import valid_rows
from sb3_pomp.dynamics import EnsembleFitInfo, ProbabilisticEnsemble

__all__ = ["EnsembleFitInfo", "EnsembleTrainer", "bootstrap_rows", "epoch_order", "gaussian_nll"]

logger = logging.getLogger(__name__)

DEFAULT_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
#: The holdout scores MBPO's stopping rule can use: the Gaussian NLL (default) or the MSE of the mean (MBPO's).
HOLDOUT_METRICS = ("nll", "mse")

EpochCallback = Callable[[int, float], None]


def _argument_names(cls: type, positional: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(name for name in inspect.signature(cls).parameters if name not in positional)


def default_weight_decays(n_layers: int) -> tuple[float, ...]:
    """The paper's per-layer L2 coefficients for 5 layers (4 hidden), else the same range spread linearly.

    :param n_layers: Number of weight layers (hidden layers plus the output layer).
    """
    return DEFAULT_WEIGHT_DECAYS if n_layers == 5 else tuple(np.linspace(2.5e-5, 1e-4, n_layers).tolist())


def gaussian_nll(mean: th.Tensor, logvar: th.Tensor, target: th.Tensor) -> th.Tensor:
    """
    Per-member Gaussian negative log-likelihood (up to a constant), averaged over samples and dims.

    :param mean: Predicted means ``[E, N, D]``.
    :param logvar: Predicted log-variances ``[E, N, D]``.
    :param target: Targets, ``[E, N, D]`` or broadcastable to it.
    :return: ``[E]``.
    """
    inv_var = th.exp(-logvar)
    return (((mean - target) ** 2) * inv_var + logvar).mean(dim=(1, 2))


def bootstrap_rows(n_members: int, n_train: int, generator: th.Generator | None = None) -> th.Tensor:
    """
    MBPO's per-member bootstrap of one fit's training split: each member's ``n_train`` rows drawn uniformly with
    replacement (``bnn.py`` draws them once, before the fit's first epoch), on the CPU.

    :param n_members: Ensemble members.
    :param n_train: Rows in the training split.
    :param generator: Optional CPU generator.
    :return: Row indices ``[n_members, n_train]``.
    """
    return th.randint(n_train, (n_members, n_train), generator=generator, device="cpu")


def epoch_order(
    n_members: int, n_train: int, generator: th.Generator | None = None, rows: th.Tensor | None = None
) -> th.Tensor:
    """
    The rows each member trains on in one epoch, in the order it sees them: a fresh random permutation per
    member of the whole split, or of the member's bootstrap ``rows`` (:func:`bootstrap_rows`), on the CPU.

    :param n_members: Ensemble members.
    :param n_train: Rows in the training split.
    :param generator: Optional CPU generator.
    :param rows: Each member's bootstrap rows ``[n_members, n_train]`` (``None``: every row once).
    :return: Row indices ``[n_members, n_train]``.
    """
    order = th.argsort(th.rand(n_members, n_train, generator=generator, device="cpu"), dim=1)
    return order if rows is None else rows.gather(1, order)


class _Split(NamedTuple):
    """Standardised training and holdout inputs and targets."""

    train_in: th.Tensor
    train_tg: th.Tensor
    hold_in: th.Tensor
    hold_tg: th.Tensor


class _Round(NamedTuple):
    """One training round between holdout checks: its mean minibatch loss and its number of gradient steps."""

    loss: th.Tensor
    n_steps: int


class _FitRollback(Exception):
    """Raised inside a fit that must keep the previous model whole; carries the message for the fit info."""


class _BestMembers:
    """
    One fit's early-stopping state: each member's best holdout score and weights so far, and the epochs (or
    holdout checks) since any member made progress.

    :param ensemble: The model being fitted.
    :param best_score: Each member's score to beat, ``[E]`` (infinity: the first round always counts).
    :param threshold: Relative gain that counts as progress.
    :param keep_any_gain: Keep a member's weights on any gain (the flat rule), not only on progress (MBPO's).
    """

    def __init__(
        self, ensemble: ProbabilisticEnsemble, best_score: th.Tensor, threshold: float, keep_any_gain: bool
    ) -> None:
        self.ensemble = ensemble
        self.score = best_score
        self.threshold = threshold
        self.keep_any_gain = keep_any_gain
        self.weights = self._current()
        self.rounds_without_progress = 0
        self.any_kept = False

    def _current(self) -> dict[str, th.Tensor]:
        return {k: v.detach().clone() for k, v in self.ensemble.named_parameters()}

    def _is_per_member(self, tensor: th.Tensor) -> bool:
        return tensor.shape[0] == self.ensemble.n_members

    def observe(self, score: th.Tensor) -> None:
        """A round's holdout score ``[E]``: keep the improved members' weights, count the rounds without progress."""
        gain = (self.score - score) / self.score.abs().clamp_min(1e-8)
        # MBPO's test, for the patience; against a best of infinity (MBPO's 1e10) every finite score is progress.
        progress = (gain > self.threshold) | th.isinf(self.score)
        keep = (gain > 0) | th.isinf(self.score) if self.keep_any_gain else progress
        if bool(keep.any()):
            self.any_kept = True
            self.score = th.where(keep, score, self.score)
            self._merge(keep)
        self.rounds_without_progress = 0 if bool(progress.any()) else self.rounds_without_progress + 1

    def _merge(self, improved: th.Tensor) -> None:
        """The improved members' current weights (and the current shared weights) become the best."""
        fresh = self._current()
        self.weights = {
            k: th.where(improved.view(-1, *([1] * (v.dim() - 1))), fresh[k], v) if self._is_per_member(v) else fresh[k]
            for k, v in self.weights.items()
        }

    @th.no_grad()
    def restore_members(self) -> None:
        """Copy each member's best weights back into the model (the shared log-variance bounds stay)."""
        for name, param in self.ensemble.named_parameters():
            if self._is_per_member(param):
                param.copy_(self.weights[name])

    @th.no_grad()
    def restore_all(self) -> None:
        """Copy the best weights back, the shared ones included."""
        for name, param in self.ensemble.named_parameters():
            param.copy_(self.weights[name])


class EnsembleTrainer:
    """
    Fits a :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` on real transitions until MBPO's early-stopping
    rule fires, then sets its elites. Owns the (fused) Adam optimiser, whose state carries over from fit to fit.

    :param ensemble: The model to train (a fitted one is trained on from its current weights).
    :param learning_rate: Adam learning rate.
    :param batch_size: Minibatch size.
    :param holdout_ratio: Fraction of the data kept out for early stopping and elite selection.
    :param max_holdout: Cap on the holdout size (MBPO: 5000).
    :param max_epochs_since_update: Early stopping patience: MBPO's rule stops after more than this many epochs in
        a row without progress (MBPO: 5), the flat rule after this many holdout checks.
    :param improvement_threshold: Relative holdout improvement that counts as progress (MBPO: 1%).
    :param holdout_metric: The holdout score of MBPO's stopping rule and snapshots: ``"nll"`` (default, our
        departure), the Gaussian negative log-likelihood, which judges the predicted variance that the model
        rollouts sample from as well as the mean; or ``"mse"`` (MBPO's), the mean's squared error, which stops
        while the variance is still far from trained when an epoch is a few minibatches (hundreds of
        transitions). Elites are chosen by holdout MSE either way. The flat rule (``steps_per_fit``) always uses
        the NLL.
    :param max_epochs: Hard cap on epochs per fit (``None``: no cap).
    :param steps_per_fit: A fixed budget of gradient steps for every fit of an already fitted model, instead of
        MBPO's epochs over the whole data: each step trains every member on its own minibatch drawn uniformly
        from the whole training split, so a refit costs the same at 5k and at 100k transitions. The holdout is
        checked every ``holdout_every`` steps: each member keeps its best snapshot (any improvement, not only
        MBPO's ``improvement_threshold``: a small budget's gains add up over refits instead of being rolled back),
        and ``max_epochs_since_update`` checks without a threshold improvement stop the fit early. The first fit
        of a fresh model always uses MBPO's rule.
        ``None`` (default): MBPO's rule for every fit.
    :param holdout_every: Gradient steps between holdout checks with ``steps_per_fit``.
    :param weight_decays: One L2 coefficient per layer (hidden layers then output layer); ``None`` uses the
        authors' values (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4) for 4 hidden layers, else a linear spread of that range.
    :param logvar_bound_coef: Coefficient of the penalty on the learned log-variance bounds.
    :param bootstrap: Train each member on its own bootstrap resample of the training split (MBPO's ``bnn.py`` and
        mbrl-lib: rows drawn with replacement once per fit, reshuffled every epoch; with ``steps_per_fit`` the
        minibatches are drawn from the member's resample), which makes the members differ more. ``False``
        (default, our departure): every member sees every training transition once per epoch, in its own order.
    """

    def __init__(
        self,
        ensemble: ProbabilisticEnsemble,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        max_epochs_since_update: int = 5,
        improvement_threshold: float = 0.01,
        max_epochs: int | None = None,
        weight_decays: Sequence[float] | None = None,
        logvar_bound_coef: float = 0.01,
        steps_per_fit: int | None = None,
        holdout_every: int = 100,
        holdout_metric: str = "nll",
        bootstrap: bool = False,
    ) -> None:
        if not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1), got {holdout_ratio}.")
        if max_epochs is not None and int(max_epochs) < 1:
            raise ValueError(f"max_epochs must be >= 1 or None (no cap), got {max_epochs}.")
        if steps_per_fit is not None and int(steps_per_fit) < 1:
            raise ValueError(f"steps_per_fit must be >= 1 or None (MBPO's epoch rule), got {steps_per_fit}.")
        if int(holdout_every) < 1:
            raise ValueError(f"holdout_every must be >= 1, got {holdout_every}.")
        if holdout_metric not in HOLDOUT_METRICS:
            raise ValueError(f"holdout_metric must be one of {HOLDOUT_METRICS}, got {holdout_metric!r}.")
        n_layers = len(ensemble.hidden_layers) + 1
        if weight_decays is None:
            weight_decays = default_weight_decays(n_layers)
        if len(weight_decays) != n_layers:
            raise ValueError(
                f"weight_decays needs one value per layer ({n_layers} for hidden_sizes={ensemble.hidden_sizes}),"
                f" got {len(weight_decays)}."
            )
        self.ensemble = ensemble
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.holdout_ratio = holdout_ratio
        self.max_holdout = max_holdout
        self.max_epochs_since_update = max_epochs_since_update
        self.improvement_threshold = improvement_threshold
        self.max_epochs = max_epochs
        self.weight_decays = tuple(float(w) for w in weight_decays)
        self.logvar_bound_coef = logvar_bound_coef
        self.steps_per_fit = None if steps_per_fit is None else int(steps_per_fit)
        self.holdout_every = int(holdout_every)
        self.holdout_metric = holdout_metric
        self.bootstrap = bool(bootstrap)
        self.optimizer = th.optim.Adam(ensemble.parameters(), lr=learning_rate, fused=True)

    def config(self) -> dict[str, Any]:
        """The constructor arguments other than ``ensemble`` (plain Python values, for saving)."""
        names = _argument_names(EnsembleTrainer, ("ensemble",))
        config = {name: getattr(self, name) for name in names}
        config["weight_decays"] = list(self.weight_decays)
        return config

    # ------------------------------------------------------------------ loss pieces
    def _decayed_weights(self) -> list[nn.Parameter]:
        """The weight matrices under weight decay, one per layer, in the order of ``weight_decays``."""
        return [layer.weight for layer in [*self.ensemble.hidden_layers, self.ensemble.output_layer]]

    def weight_decay_loss(self) -> th.Tensor:
        """The per-layer L2 term ``sum_l wd_l / 2 ||W_l||^2`` (its value; :meth:`add_weight_decay_grads` adds
        its gradient)."""
        return sum(0.5 * wd * w.detach().pow(2).sum() for wd, w in zip(self.weight_decays, self._decayed_weights()))

    @th.no_grad()
    def add_weight_decay_grads(self) -> None:
        """``grad W_l += wd_l W_l``: the gradient of the L2 term, added in two fused ops after ``backward``
        instead of building the term into every minibatch's graph (the same update, in less time)."""
        weights = self._decayed_weights()
        th._foreach_add_([w.grad for w in weights], th._foreach_mul(weights, list(self.weight_decays)))

    def _minibatch_loss(self, inputs: th.Tensor, targets: th.Tensor) -> th.Tensor:
        """Summed member NLLs plus the log-variance bound penalty (the weight decay goes into the gradients)."""
        mean, logvar = self.ensemble(inputs)
        loss = gaussian_nll(mean, logvar, targets).sum()
        return loss + self.logvar_bound_coef * (self.ensemble.max_logvar.sum() - self.ensemble.min_logvar.sum())

    @th.no_grad()
    def holdout_errors(self, inputs: th.Tensor, targets: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Per-member holdout NLL and MSE.

        :param inputs: Standardised inputs ``[N, input_dim]``.
        :param targets: Standardised targets ``[N, output_dim]``.
        :return: NLL and MSE, ``[E]`` each.
        """
        x = inputs.unsqueeze(0).expand(self.ensemble.n_members, -1, -1)
        mean, logvar = self.ensemble(x)
        target = targets.unsqueeze(0)
        return gaussian_nll(mean, logvar, target), ((mean - target) ** 2).mean(dim=(1, 2))

    def _restore_state(self, model_state: dict[str, th.Tensor], optimizer_state: dict) -> None:
        self.ensemble.load_state_dict(model_state)
        self.optimizer.load_state_dict(optimizer_state)

    # ------------------------------------------------------------------ fit
    def fit(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        next_obs: th.Tensor,
        generator: th.Generator | None = None,
        epoch_callback: EpochCallback | None = None,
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
        model_before = {k: v.detach().clone() for k, v in self.ensemble.state_dict().items()}
        optimizer_before = copy.deepcopy(self.optimizer.state_dict())
        info = EnsembleFitInfo()
        try:
            self._fit(info, obs, actions, rewards, next_obs, generator, optimizer_before, epoch_callback)
        except _FitRollback as rollback:
            self._restore_state(model_before, optimizer_before)
            return EnsembleFitInfo(improved=False, message=str(rollback))
        except BaseException:
            self._restore_state(model_before, optimizer_before)
            raise
        return info

    def _fit(
        self,
        info: EnsembleFitInfo,
        obs: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        next_obs: th.Tensor,
        generator: th.Generator | None,
        optimizer_before: dict,
        epoch_callback: EpochCallback | None,
    ) -> None:
        """The fit proper, filling ``info``; raises :class:`_FitRollback` to keep the previous model."""
        start = time.perf_counter()
        inputs, targets = self._finite_pairs(obs, actions, rewards, next_obs)
        n = inputs.shape[0]
        if n < 2:
            info.improved = False
            info.message = f"not enough finite transitions to train the model ({n})"
            return
        flat = self.steps_per_fit is not None and self.ensemble.is_fitted  # a fresh model: MBPO's rule
        split = self._split_and_normalize(inputs, targets, generator)
        n_rounds, n_steps, train_loss = self._train_until_stopped(
            split, generator, optimizer_before, info, epoch_callback, flat=flat
        )
        # Passes over the training data (with steps_per_fit: the equivalent number, rounded up).
        epochs = -(-n_steps * self.batch_size // split.train_in.shape[0]) if flat else n_rounds
        hold_nll, hold_mse = self.holdout_errors(split.hold_in, split.hold_tg)
        if not bool(th.isfinite(hold_mse).all()):
            message = "model training produced non-finite predictions: kept the previous model"
            logger.warning("Ensemble fit: %s. Check rewards/observations for NaN or huge values.", message)
            raise _FitRollback(message)
        elites = th.argsort(hold_mse)[: self.ensemble.n_elites]
        self.ensemble.mark_fitted(elites)
        self._fill_info(info, epochs, train_loss, hold_nll, hold_mse, split)
        info.gradient_steps = n_steps
        info.seconds = time.perf_counter() - start

    @staticmethod
    def _finite_pairs(
        obs: th.Tensor, actions: th.Tensor, rewards: th.Tensor, next_obs: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """Model inputs ``[obs, action]`` and targets ``[reward, next_obs - obs]``, non-finite rows dropped."""
        inputs = th.cat([obs, actions], dim=-1)
        targets = th.cat([rewards.reshape(-1, 1), next_obs - obs], dim=-1)
        finite = valid_rows((inputs, targets))
        n_bad = int((~finite).sum())
        if n_bad:
            logger.warning("Ensemble fit: dropped %d transitions with non-finite values (NaN/inf).", n_bad)
            inputs, targets = inputs[finite], targets[finite]
        return inputs, targets

    def _split_and_normalize(self, inputs: th.Tensor, targets: th.Tensor, generator: th.Generator | None) -> _Split:
        """Random holdout split (capped), normalisers refit on the training part, both parts standardised."""
        n = inputs.shape[0]
        device = self.ensemble.input_mean.device
        perm = th.randperm(n, generator=generator, device="cpu").to(device)
        n_holdout = max(1, min(int(n * self.holdout_ratio), self.max_holdout))
        holdout_idx, train_idx = perm[:n_holdout], perm[n_holdout:]
        if train_idx.numel() == 0:
            train_idx = holdout_idx
        model = self.ensemble
        model.set_normalizers(inputs[train_idx], targets[train_idx])
        norm_in = (inputs - model.input_mean) / model.input_std
        norm_tg = (targets - model.target_mean) / model.target_std
        return _Split(norm_in[train_idx], norm_tg[train_idx], norm_in[holdout_idx], norm_tg[holdout_idx])

    def _gradient_step(self, inputs: th.Tensor, targets: th.Tensor) -> th.Tensor:
        """One Adam step of every member on its minibatch (``[E, B, ...]``); the loss, detached."""
        loss = self._minibatch_loss(inputs, targets)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.add_weight_decay_grads()
        self.optimizer.step()
        return loss.detach()

    def _train_epoch(
        self, train_in: th.Tensor, train_tg: th.Tensor, generator: th.Generator | None, rows: th.Tensor | None
    ) -> _Round:
        """One pass over the training data (or each member's bootstrap ``rows``), each member in its own order."""
        n_train, device = train_in.shape[0], train_in.device
        order = epoch_order(self.ensemble.n_members, n_train, generator, rows).to(device)
        n_batches = max(1, -(-n_train // self.batch_size))
        epoch_loss = th.zeros((), device=device)
        for b in range(n_batches):
            idx = order[:, b * self.batch_size : (b + 1) * self.batch_size]
            epoch_loss = epoch_loss + self._gradient_step(train_in[idx], train_tg[idx])
        return _Round(epoch_loss / n_batches, n_batches)

    def _train_steps(
        self,
        train_in: th.Tensor,
        train_tg: th.Tensor,
        n_steps: int,
        generator: th.Generator | None,
        rows: th.Tensor | None,
    ) -> _Round:
        """``n_steps`` gradient steps, each member on its own minibatch drawn uniformly from the whole split (or
        from its bootstrap ``rows``)."""
        n_members, n_train, device = self.ensemble.n_members, train_in.shape[0], train_in.device
        draws = th.randint(n_train, (n_steps, n_members, self.batch_size), generator=generator, device="cpu")
        draws = draws.to(device)
        member_rows = None if rows is None else rows.to(device)
        loss = th.zeros((), device=device)
        for step in range(n_steps):
            idx = draws[step] if member_rows is None else member_rows.gather(1, draws[step])
            loss = loss + self._gradient_step(train_in[idx], train_tg[idx])
        return _Round(loss / n_steps, n_steps)

    def _rounds(self, split: _Split, generator: th.Generator | None, flat: bool) -> Iterator[_Round]:
        """The training rounds between holdout checks: epochs (MBPO's rule, up to ``max_epochs``), or chunks of
        ``holdout_every`` gradient steps up to ``steps_per_fit`` (``flat``); with ``bootstrap`` on each member's
        resample, drawn once for the fit."""
        n_train = split.train_in.shape[0]
        rows = bootstrap_rows(self.ensemble.n_members, n_train, generator) if self.bootstrap else None
        if not flat:
            epoch = 0
            while self.max_epochs is None or epoch < self.max_epochs:
                epoch += 1
                yield self._train_epoch(split.train_in, split.train_tg, generator, rows)
            return
        remaining = int(self.steps_per_fit or 0)
        while remaining > 0:
            n_steps = min(self.holdout_every, remaining)
            remaining -= n_steps
            yield self._train_steps(split.train_in, split.train_tg, n_steps, generator, rows)

    def _train_until_stopped(
        self,
        split: _Split,
        generator: th.Generator | None,
        optimizer_before: dict,
        info: EnsembleFitInfo,
        epoch_callback: EpochCallback | None,
        flat: bool = False,
    ) -> tuple[int, int, th.Tensor]:
        """
        Train until the stopping rule fires or ``max_epochs`` / ``steps_per_fit`` run out, then restore each
        member's best snapshot. The holdout is checked after every epoch, or every ``holdout_every`` steps
        (``flat``).

        MBPO's rule (epochs, ``bnn.py``'s ``train``): every member's best starts at infinity, so the first epoch on
        the new data is always kept and a refit never returns to its pre-refit weights; a member's snapshot is
        replaced when its holdout score (``holdout_metric``: NLL, or MBPO's MSE) improves by more than
        ``improvement_threshold`` relative to its snapshot's; the fit stops when more than
        ``max_epochs_since_update`` epochs in a row improved no member.

        The flat rule (``steps_per_fit``): a member's best starts at its holdout NLL before the refit and every
        improvement is kept (a small budget's gains, each below the threshold, would otherwise be lost), so a
        member whose budget brought nothing keeps its weights; ``max_epochs_since_update`` checks without a
        threshold improvement stop it.

        :return: The number of rounds (epochs, or holdout checks when ``flat``), of gradient steps and the last
            round's training loss (with the weight decay term).
        """
        if flat:
            start, _ = self.holdout_errors(split.hold_in, split.hold_tg)
            start = th.where(th.isfinite(start), start, th.full_like(start, float("inf")))
        else:
            start = th.full((self.ensemble.n_members,), float("inf"), device=split.train_in.device)
        best = _BestMembers(self.ensemble, start, self.improvement_threshold, keep_any_gain=flat)
        n_rounds, n_steps = 0, 0
        train_loss = th.full((), float("nan"), device=split.train_in.device)
        for round_ in self._rounds(split, generator, flat):
            train_loss = round_.loss + self.weight_decay_loss()
            n_rounds += 1
            n_steps += round_.n_steps
            hold_nll, hold_round_mse = self.holdout_errors(split.hold_in, split.hold_tg)
            if epoch_callback is not None:
                epoch_callback(n_rounds, float(hold_round_mse.mean()))
            if not bool(th.isfinite(hold_nll).all() and th.isfinite(hold_round_mse).all()):
                self._recover_from_nonfinite(n_rounds, best, optimizer_before, info)
                break
            best.observe(hold_round_mse if self.holdout_metric == "mse" and not flat else hold_nll)
            # MBPO stops after more than max_epochs_since_update epochs without progress; the flat rule at as many.
            if best.rounds_without_progress > self.max_epochs_since_update - int(flat):
                break
        best.restore_members()
        return n_rounds, n_steps, train_loss

    def _recover_from_nonfinite(
        self, epoch: int, best: _BestMembers, optimizer_before: dict, info: EnsembleFitInfo
    ) -> None:
        """A non-finite holdout loss: back to the best snapshot, or (nothing learnt yet) to the previous model."""
        if not best.any_kept:
            # Nothing learnt in this fit: the old weights under the new normalisers would be a model
            # that nobody trained. Keep the previous model whole (weights, normalisers, elites, Adam).
            message = (
                f"non-finite holdout loss in epoch {epoch} of model training, before any epoch improved: "
                "kept the previous model"
            )
            logger.warning("Ensemble fit: %s. Check the data for huge values and the model lr.", message)
            raise _FitRollback(message)
        best.restore_all()
        # The Adam moments may hold NaN/inf now: keep the ones from before this fit.
        self.optimizer.load_state_dict(copy.deepcopy(optimizer_before))
        info.message = "non-finite holdout loss during model training: restored the best snapshot"
        logger.warning("Ensemble fit: %s.", info.message)

    def _fill_info(
        self,
        info: EnsembleFitInfo,
        epochs: int,
        train_loss: th.Tensor,
        hold_nll: th.Tensor,
        hold_mse: th.Tensor,
        split: _Split,
    ) -> None:
        """Fill ``info`` after a successful fit (the elites already set)."""
        elites = self.ensemble.elites
        mse = hold_mse.cpu().numpy()
        info.epochs = epochs
        info.train_loss = float(train_loss)
        info.holdout_loss = float(hold_nll[elites].mean())
        info.holdout_mse = float(np.mean(mse[elites.cpu().numpy()]))
        info.holdout_mse_per_member = [float(m) for m in mse]
        info.elites = [int(e) for e in elites.cpu()]
        info.n_train = int(split.train_in.shape[0])
        info.n_holdout = int(split.hold_in.shape[0])
