"""SAC's entropy temperature alpha (fixed, or learned towards a target entropy) for POMP's actor and critic."""

from __future__ import annotations

import torch as th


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


class Temperature:
    """
    SAC's entropy temperature alpha, as in SB3's SAC: ``ent_coef="auto"`` (or ``"auto_<init>"``) learns
    ``log alpha`` with Adam towards ``target_entropy`` (``"auto"``: ``-dim(A)``); a float fixes alpha.

    :param ent_coef: ``"auto"``, ``"auto_<init>"`` or a float.
    :param target_entropy: ``"auto"`` or a float.
    :param action_dim: The action dimension (for ``target_entropy="auto"``).
    :param learning_rate: Adam's learning rate for ``log alpha``.
    :param device: Where the tensors live.
    :raises ValueError: For an initial value ``<= 0``.
    """

    def __init__(
        self,
        ent_coef: str | float,
        target_entropy: str | float,
        action_dim: int,
        learning_rate: float,
        device: th.device,
    ) -> None:
        if target_entropy == "auto":
            self.target_entropy = -float(action_dim)
        else:
            self.target_entropy = float(target_entropy)
        #: ``log alpha`` (learned) and its optimiser; ``None`` with a fixed temperature.
        self.log_ent_coef: th.Tensor | None = None
        self.optimizer: th.optim.Adam | None = None
        #: The fixed alpha; ``None`` when it is learned.
        self.fixed: th.Tensor | None = None
        if isinstance(ent_coef, str) and ent_coef.startswith("auto"):
            init_value = float(ent_coef.split("_")[1]) if "_" in ent_coef else 1.0
            if init_value <= 0.0:
                raise ValueError(f"POMP: the initial value of ent_coef must be > 0, got {ent_coef!r}.")
            self.log_ent_coef = th.log(th.ones(1, device=device) * init_value).requires_grad_(True)
            self.optimizer = th.optim.Adam([self.log_ent_coef], lr=learning_rate, fused=True)
        else:
            self.fixed = th.tensor(float(ent_coef), device=device)

    @property
    def learned(self) -> bool:
        """Whether alpha is learned."""
        return self.log_ent_coef is not None

    def value(self) -> th.Tensor:
        """alpha now (detached)."""
        if self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        assert self.fixed is not None
        return self.fixed
