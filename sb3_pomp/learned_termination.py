"""
A learned termination rule for envs that have no written one (issue 33): a classifier of ``terminated`` from the
state after a step, trained on the real buffer's termination flags, and called like the rules of
:mod:`sb3_pomp.termination`:

.. code-block:: python

    done = termination(obs, action, next_obs)  # [..., n], [..., m], [..., n] -> bool tensor [...]

Like those rules (and like gymnasium's MuJoCo and classic-control envs, and MBPO's rule files) it decides from
``next_obs`` alone; ``obs`` and ``action`` are accepted for the common signature. Time-limit truncations are not
terminations: the fit is given SB3's ``dones`` with the ``timeouts`` removed.

Class imbalance: a Hopper episode ends once per several hundred steps, so terminations are 0.1-1% of a buffer.
Each training minibatch draws half of its rows from the terminal transitions and half from the others (with
replacement), which trains the classifier as if both classes were equally likely (the balanced logit); the
decision is ``balanced logit > 0``, i.e. a missed termination weighs as much as a false one per class, which
favours recall (a missed termination lets the model rollouts, the MAAC loss and the planner value states past
a real end). :meth:`LearnedTermination.probability` corrects the balanced logit by the buffer's class odds (Bayes'
rule), the calibrated probability that the fit's Brier score measures.

Too few terminations: with fewer than ``min_terminations`` terminal transitions in the buffer the classifier is
not trained and predicts no termination (an env that never terminates learns "never" this way, without a special
case); :class:`TerminationTrainer` reports it and POMP warns while at least one termination was seen.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch as th
import torch.nn.functional as F
from torch import nn

__all__ = ["LearnedTermination", "TerminationFitInfo", "TerminationTrainer"]


class LearnedTermination(nn.Module):
    """
    ``P(terminated | next_obs)`` as an MLP on standardised observations; the module's call is the decision,
    a bool tensor like a rule's. Everything (weights, standardisation, class odds, whether it is trained) is in
    its state dict, so it travels with ``save``/``load`` and ``.to(device)``.

    :param obs_dim: Observation size.
    :param action_dim: Action size (for the common signature only).
    :param hidden_sizes: Hidden layers of the MLP.
    :param min_terminations: Terminal transitions needed before the classifier is trained (fewer: it predicts
        none).
    """

    def __init__(
        self, obs_dim: int, action_dim: int, hidden_sizes: Sequence[int] = (128, 128), min_terminations: int = 10
    ) -> None:
        super().__init__()
        if int(min_terminations) < 1:
            raise ValueError(f"min_terminations must be >= 1, got {min_terminations}.")
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.min_terminations = int(min_terminations)
        layers: list[nn.Module] = []
        width = self.obs_dim
        for hidden in self.hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.SiLU()]
            width = hidden
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("input_mean", th.zeros(self.obs_dim))
        self.register_buffer("input_std", th.ones(self.obs_dim))
        #: log(n_terminal / n_other) of the last fit: balanced logit + this = the calibrated logit.
        self.register_buffer("log_class_odds", th.zeros(()))
        #: Whether the classifier was trained (else it predicts no termination).
        self.register_buffer("active", th.zeros((), dtype=th.bool))
        self.register_buffer("n_terminations", th.zeros((), dtype=th.long))

    def config(self) -> dict:
        """The constructor arguments (plain values, for saving)."""
        return dict(
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            hidden_sizes=list(self.hidden_sizes),
            min_terminations=self.min_terminations,
        )

    def balanced_logit(self, next_obs: th.Tensor) -> th.Tensor:
        """The classifier's logit as trained, on balanced classes: ``[..., n]`` -> ``[...]``."""
        if next_obs.shape[-1] != self.obs_dim:
            raise ValueError(f"LearnedTermination expects observations of size {self.obs_dim}, got {next_obs.shape}.")
        x = th.nan_to_num((next_obs - self.input_mean) / self.input_std, nan=0.0, posinf=0.0, neginf=0.0)
        return self.net(x.reshape(-1, self.obs_dim)).reshape(next_obs.shape[:-1])

    def forward(self, obs: th.Tensor, act: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The decision: terminal where the balanced logit is positive, or where ``next_obs`` is not finite (an
        env that can terminate: as the rules), once trained; all ``False`` before."""
        with th.no_grad():  # a decision: no gradient flows through it (nor through the rules)
            terminal = (self.balanced_logit(next_obs) > 0) | ~th.isfinite(next_obs).all(dim=-1)
        return terminal & self.active

    def probability(self, obs: th.Tensor, act: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The calibrated ``P(terminated)`` under the buffer's class frequencies (0 while not trained)."""
        with th.no_grad():
            p = th.sigmoid(self.balanced_logit(next_obs) + self.log_class_odds)
        return th.where(self.active, p, th.zeros_like(p))


@dataclass
class TerminationFitInfo:
    """What one :meth:`TerminationTrainer.fit` did (logged under ``model/termination_``)."""

    n_transitions: int = 0
    n_terminations: int = 0
    trained: bool = False
    gradient_steps: int = 0
    #: On the held-out transitions (stratified: a share of the terminal ones and of the others).
    holdout_terminations: int = 0
    holdout_recall: float = float("nan")
    holdout_precision: float = float("nan")
    holdout_agreement: float = float("nan")
    holdout_brier: float = float("nan")
    seconds: float = 0.0
    message: str = ""


class TerminationTrainer:
    """
    Fits a :class:`LearnedTermination` on real transitions (warm-started from its last fit, as the dynamics
    refits are): ``n_steps`` Adam steps on balanced minibatches, the held-out balanced cross-entropy checked every
    ``check_every`` steps, the best snapshot kept (the first check always counts: a refit never returns to its
    pre-refit weights).

    :param model: The classifier.
    :param learning_rate: Adam learning rate.
    :param batch_size: Rows per minibatch (half terminal, half not).
    :param n_steps: Gradient steps per fit.
    :param check_every: Steps between held-out checks.
    :param holdout_ratio: Share of each class held out.
    :param weight_decay: Adam's L2 coefficient.
    """

    def __init__(
        self,
        model: LearnedTermination,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        n_steps: int = 1000,
        check_every: int = 100,
        holdout_ratio: float = 0.2,
        weight_decay: float = 1e-5,
    ) -> None:
        if not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1), got {holdout_ratio}.")
        if min(int(batch_size), int(n_steps), int(check_every)) < 1:
            raise ValueError("batch_size, n_steps and check_every must be >= 1.")
        self.model = model
        self.batch_size, self.n_steps, self.check_every = int(batch_size), int(n_steps), int(check_every)
        self.holdout_ratio = float(holdout_ratio)
        self.optimizer = th.optim.Adam(model.net.parameters(), lr=learning_rate, weight_decay=weight_decay)

    def _split(self, rows: th.Tensor, generator: th.Generator | None) -> tuple[th.Tensor, th.Tensor]:
        """Random (train, holdout) indices of ``rows``, at least one of each when there are two or more."""
        perm = rows[th.randperm(rows.numel(), generator=generator).to(rows.device)]
        n_hold = min(max(1, int(round(rows.numel() * self.holdout_ratio))), rows.numel() - 1) if rows.numel() > 1 else 0
        return perm[n_hold:], perm[:n_hold]

    def _balanced_loss(self, logits: th.Tensor, labels: th.Tensor) -> th.Tensor:
        """Mean of the two classes' mean cross-entropies (what a balanced minibatch estimates)."""
        losses = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
        pos, neg = labels > 0.5, labels <= 0.5
        parts = [losses[mask].mean() for mask in (pos, neg) if bool(mask.any())]
        return sum(parts) / len(parts)

    def fit(
        self, next_obs: th.Tensor, terminated: th.Tensor, generator: th.Generator | None = None
    ) -> TerminationFitInfo:
        """
        Fit on ``next_obs [N, n]`` and ``terminated [N]`` (true terminations only; rows with non-finite
        observations are dropped).

        :return: What the fit did; ``trained`` is False (and the model predicts no termination) with fewer than the
            model's ``min_terminations`` terminal transitions.
        """
        start = time.perf_counter()
        model = self.model
        finite = th.isfinite(next_obs).all(dim=-1)
        x, y = next_obs[finite], terminated[finite].float()
        n, n_pos = int(y.numel()), int(y.sum())
        info = TerminationFitInfo(n_transitions=n, n_terminations=n_pos)
        model.n_terminations.fill_(n_pos)
        if n_pos < model.min_terminations:
            model.active.fill_(False)
            info.message = (
                f"{n_pos} terminations in {n} real transitions, fewer than the {model.min_terminations} needed to "
                "learn the termination rule: it predicts none until then"
            )
            info.seconds = time.perf_counter() - start
            return info
        pos_rows, neg_rows = th.nonzero(y > 0.5).flatten(), th.nonzero(y <= 0.5).flatten()
        pos_train, pos_hold = self._split(pos_rows, generator)
        neg_train, neg_hold = self._split(neg_rows, generator)
        model.input_mean.copy_(x.mean(dim=0))
        model.input_std.copy_(x.std(dim=0).clamp_min(1e-6) if n > 1 else th.ones_like(model.input_mean))
        model.log_class_odds.fill_(math.log(n_pos / max(n - n_pos, 1)))
        hold = th.cat([pos_hold, neg_hold])
        best_loss, best_state = math.inf, copy.deepcopy(model.net.state_dict())
        half = max(1, self.batch_size // 2)
        draws_pos = pos_train[th.randint(pos_train.numel(), (self.n_steps, half), generator=generator)]
        if neg_train.numel():
            draws_neg = neg_train[th.randint(neg_train.numel(), (self.n_steps, half), generator=generator)]
        else:
            draws_neg = draws_pos[:, :0]
        labels = th.cat([th.ones(half), th.zeros(draws_neg.shape[1])]).to(x.device)
        for step in range(self.n_steps):
            rows = th.cat([draws_pos[step], draws_neg[step]])
            loss = F.binary_cross_entropy_with_logits(model.balanced_logit(x[rows]), labels)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            if (step + 1) % self.check_every == 0 or step + 1 == self.n_steps:
                with th.no_grad():
                    hold_loss = float(self._balanced_loss(model.balanced_logit(x[hold]), y[hold]))
                if hold_loss < best_loss:
                    best_loss, best_state = hold_loss, copy.deepcopy(model.net.state_dict())
        model.net.load_state_dict(best_state)
        model.active.fill_(True)
        info.trained, info.gradient_steps = True, self.n_steps
        self._fill_holdout(info, x[hold], y[hold])
        info.seconds = time.perf_counter() - start
        return info

    @th.no_grad()
    def _fill_holdout(self, info: TerminationFitInfo, x: th.Tensor, y: th.Tensor) -> None:
        logit = self.model.balanced_logit(x)
        decided = logit > 0
        p = th.sigmoid(logit + self.model.log_class_odds)
        truth = y > 0.5
        info.holdout_terminations = int(truth.sum())
        info.holdout_recall = float((decided & truth).sum() / truth.sum().clamp_min(1))
        info.holdout_precision = float((decided & truth).sum() / decided.sum()) if bool(decided.any()) else float("nan")
        info.holdout_agreement = float((decided == truth).float().mean())
        info.holdout_brier = float(((p - y) ** 2).mean())
