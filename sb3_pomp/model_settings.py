"""
The learned model's settings as one typed object: the ensemble's architecture and its trainer's rule.

:class:`ModelSettings` builds the :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` and its
:class:`~sb3_pomp.model_trainer.EnsembleTrainer`. POMP makes one from its constructor arguments
(``n_ensemble``, ``model_*``; :func:`sb3_pomp.pomp.arguments.model_settings`), :class:`sb3_pomp.PlannedAgent`
from its ``model_kwargs``; both then build the model and its trainer the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torch import nn

from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_trainer import EnsembleTrainer


@dataclass(frozen=True)
class ModelSettings:
    """
    The learned model's settings (MBPO's values by default).

    :param n_members: Ensemble members.
    :param n_elites: Elite members (the ones that predict).
    :param hidden_sizes: Hidden layers of each member.
    :param activation_fn: Hidden activation.
    :param learning_rate: The trainer's Adam learning rate.
    :param batch_size: Minibatch size.
    :param holdout_ratio: Fraction of the data kept out for early stopping and elite selection.
    :param max_holdout: Cap on the holdout size.
    :param max_epochs_since_update: Early-stopping patience (MBPO's rule: more than this many epochs without
        progress).
    :param improvement_threshold: Relative holdout gain that counts as progress.
    :param max_epochs: Cap on epochs per fit (``None``: none).
    :param weight_decays: One L2 coefficient per layer (``None``: the authors' values).
    :param logvar_bound_coef: Weight of the penalty on the learned log-variance bounds.
    :param steps_per_fit: A fixed budget of gradient steps per refit of a fitted model (``None``: MBPO's epochs).
    :param holdout_every: Gradient steps between holdout checks with ``steps_per_fit``.
    :param holdout_metric: The holdout score of the stopping rule: ``"nll"`` (default, our departure) or ``"mse"``
        (MBPO's); see :class:`~sb3_pomp.model_trainer.EnsembleTrainer`.
    :param bootstrap: Train each member on its own bootstrap resample of the data (MBPO's; default ``False``, every
        member sees all of it); see :class:`~sb3_pomp.model_trainer.EnsembleTrainer`.
    :param standardize_targets: Standardise the model's targets (the authors'; default) or keep them raw (MBPO's);
        see :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble`.
    """

    n_members: int = 7
    n_elites: int = 5
    hidden_sizes: tuple[int, ...] = (200, 200, 200, 200)
    activation_fn: type[nn.Module] = nn.SiLU
    learning_rate: float = 1e-3
    batch_size: int = 256
    holdout_ratio: float = 0.2
    max_holdout: int = 5000
    max_epochs_since_update: int = 5
    improvement_threshold: float = 0.01
    max_epochs: int | None = None
    weight_decays: tuple[float, ...] | None = None
    logvar_bound_coef: float = 0.01
    steps_per_fit: int | None = None
    holdout_every: int = 100
    holdout_metric: str = "nll"
    bootstrap: bool = False
    standardize_targets: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(size) for size in self.hidden_sizes))
        if self.weight_decays is not None:
            object.__setattr__(self, "weight_decays", tuple(float(decay) for decay in self.weight_decays))
        if not 1 <= int(self.n_elites) <= int(self.n_members):
            raise ValueError(f"n_elites must be in [1, n_members={self.n_members}], got {self.n_elites}.")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The settings' names, in order."""
        return tuple(field.name for field in dataclasses.fields(cls))

    def replace(self, changes: Mapping[str, Any]) -> ModelSettings:
        """
        These settings with some changed.

        :param changes: New values by name.
        :raises ValueError: For a name that is not a setting, listing the valid ones.
        """
        unknown = sorted(set(changes) - set(self.field_names()))
        if unknown:
            raise ValueError(f"Unknown model argument(s) {unknown}. Valid keys: {', '.join(self.field_names())}.")
        return dataclasses.replace(self, **changes)

    def ensemble(self, obs_dim: int, action_dim: int) -> ProbabilisticEnsemble:
        """A new ensemble of this architecture for ``obs_dim``-dim observations and ``action_dim``-dim actions."""
        return ProbabilisticEnsemble(
            obs_dim,
            action_dim,
            int(self.n_members),
            int(self.n_elites),
            self.hidden_sizes,
            self.activation_fn,
            standardize_targets=bool(self.standardize_targets),
        )

    def trainer(self, ensemble: ProbabilisticEnsemble) -> EnsembleTrainer:
        """A new trainer of ``ensemble`` with these settings (it owns the optimiser)."""
        return EnsembleTrainer(
            ensemble,
            learning_rate=float(self.learning_rate),
            batch_size=int(self.batch_size),
            holdout_ratio=float(self.holdout_ratio),
            max_holdout=int(self.max_holdout),
            max_epochs_since_update=int(self.max_epochs_since_update),
            improvement_threshold=float(self.improvement_threshold),
            max_epochs=self.max_epochs,
            weight_decays=self.weight_decays,
            logvar_bound_coef=float(self.logvar_bound_coef),
            steps_per_fit=self.steps_per_fit,
            holdout_every=int(self.holdout_every),
            holdout_metric=str(self.holdout_metric),
            bootstrap=bool(self.bootstrap),
        )
