"""SAC's entropy temperature alpha (fixed, or learned towards a target entropy) for POMP's actor and critic."""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm


def temperature_gradient(
    log_prob: th.Tensor, log_ent_coef: th.Tensor, target_entropy: float
) -> tuple[th.Tensor, th.Tensor]:
    """
    SAC's temperature loss ``J(alpha) = -E[log alpha (log pi + target_entropy)]`` and its gradient with respect to
    ``log alpha``, ``-(E[log pi] + target_entropy)``, in closed form: what autograd would compute, without
    building and running a graph per update.

    :param log_prob: Log-probabilities of the actor's actions (any shape; detached here).
    :param log_ent_coef: ``log alpha``, shape ``[1]``.
    :param target_entropy: The target entropy.
    :return: The gradient (shaped like ``log_ent_coef``) and the loss value.
    """
    grad = -(log_prob.detach().mean() + target_entropy)
    loss = (log_ent_coef.detach() * grad).sum()
    return grad.reshape_as(log_ent_coef), loss


class EntropyTemperature(OffPolicyAlgorithm):
    """
    The temperature half of :class:`sb3_pomp.POMP` (a base class of it, never used alone), as in SB3's SAC:
    ``ent_coef="auto"`` (or ``"auto_<init>"``) learns ``log alpha`` with Adam towards ``target_entropy``
    (``"auto"``: ``-dim(A)``); a float fixes alpha. The attributes (``log_ent_coef``, ``ent_coef_optimizer``,
    ``ent_coef_tensor``) are SAC's, so they save and load as SAC's do.
    """

    ent_coef: str | float
    target_entropy: str | float
    log_ent_coef: th.Tensor | None
    ent_coef_optimizer: th.optim.Adam | None

    def _setup_temperature(self) -> None:
        """Resolve ``target_entropy`` and create alpha (learned or fixed); called by ``_setup_model``."""
        if self.target_entropy == "auto":
            self.target_entropy = float(-np.prod(self.action_space.shape).astype(np.float32))  # type: ignore[union-attr]
        else:
            self.target_entropy = float(self.target_entropy)
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            init_value = float(self.ent_coef.split("_")[1]) if "_" in self.ent_coef else 1.0
            if init_value <= 0.0:
                raise ValueError(f"POMP: the initial value of ent_coef must be > 0, got {self.ent_coef!r}.")
            self.log_ent_coef = th.log(th.ones(1, device=self.device) * init_value).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=True)
        else:
            self.ent_coef_tensor = th.tensor(float(self.ent_coef), device=self.device)

    def _ent_coef(self) -> th.Tensor:
        if self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor

    def _temperature_step(self, log_prob: th.Tensor) -> th.Tensor:
        """
        One Adam step on SAC's temperature loss, its gradient (:func:`temperature_gradient`) written into
        ``.grad`` directly.

        :param log_prob: Log-probabilities of the actor's actions (any shape; detached here).
        :return: The loss value (before the step), for logging.
        """
        assert self.log_ent_coef is not None and self.ent_coef_optimizer is not None
        self.log_ent_coef.grad, loss = temperature_gradient(log_prob, self.log_ent_coef, float(self.target_entropy))
        self.ent_coef_optimizer.step()
        return loss
