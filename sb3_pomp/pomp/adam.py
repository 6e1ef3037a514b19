"""
Adam's step as tensor ops on explicit tensors, for POMP's compiled whole update (``compile_updates="update"``).

``torch.optim.Adam.step`` cannot be part of a compiled graph as POMP uses it: the fused kernel
(``fused=True``, POMP's default) is excluded from tracing (``torch.compiler.disable``), so Dynamo breaks the
graph at every step. :func:`adam_step_` is the same update written as ``torch._foreach_*`` ops on the
optimiser's own state tensors (moments and step counters, taken from ``optimizer.state`` and created as
``torch.optim.Adam`` creates them), which inductor fuses with the gradient computation. The optimiser object
keeps its state, so saving, loading and the snapshot that undoes a faulty ``train()`` call see the same
tensors as in eager mode, and eager and compiled training can alternate.

Supported: ``torch.optim.Adam`` and ``AdamW`` (L2 or decoupled weight decay) with one parameter group, without
``amsgrad`` or ``maximize``. The learning rate is read from the parameter group at every ``train()`` call, so
SB3's learning-rate schedules apply as in eager mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch as th


@dataclass(frozen=True)
class AdamSettings:
    """
    The constant hyperparameters of an Adam optimiser (the compiled update specialises on them).

    :param beta1: Decay of the first moment.
    :param beta2: Decay of the second moment.
    :param eps: Added to the denominator.
    :param weight_decay: Weight decay coefficient (0: none).
    :param decoupled_weight_decay: AdamW's decay of the weights instead of Adam's L2 term in the gradient.
    """

    beta1: float
    beta2: float
    eps: float
    weight_decay: float
    decoupled_weight_decay: bool

    @classmethod
    def of(cls, optimizer: th.optim.Optimizer, name: str) -> AdamSettings:
        """
        The settings of ``optimizer``, or a ``ValueError`` if :func:`adam_step_` cannot replace its step.

        :param optimizer: The optimiser.
        :param name: Its name in the error message (e.g. ``"actor"``).
        """
        problem = unsupported_adam(optimizer)
        if problem is not None:
            raise ValueError(
                f"POMP(compile_updates='update'): the {name} optimiser {problem}. Use torch.optim.Adam or AdamW "
                "with one parameter group, or compile_updates=True (compiled losses, any optimiser)."
            )
        group = optimizer.param_groups[0]
        beta1, beta2 = (float(beta) for beta in group["betas"])
        return cls(
            beta1,
            beta2,
            float(group["eps"]),
            float(group["weight_decay"]),
            bool(group.get("decoupled_weight_decay", False)),
        )


def unsupported_adam(optimizer: th.optim.Optimizer) -> str | None:
    """Why :func:`adam_step_` cannot replace ``optimizer.step()`` (``None``: it can)."""
    if not isinstance(optimizer, th.optim.Adam):
        return f"is a {type(optimizer).__name__}, not Adam"
    if len(optimizer.param_groups) != 1:
        return f"has {len(optimizer.param_groups)} parameter groups"
    group = optimizer.param_groups[0]
    for option in ("amsgrad", "maximize", "differentiable"):
        if group.get(option, False):
            return f"uses {option}=True"
    return None


class AdamTensors(NamedTuple):
    """
    The tensors one Adam step reads and updates in place: the parameters, their moments and step counters
    (the optimiser's own state), and the learning rate as a 0-d tensor (a new value is not a new graph).
    """

    params: list[th.Tensor]
    exp_avgs: list[th.Tensor]
    exp_avg_sqs: list[th.Tensor]
    steps: list[th.Tensor]
    lr: th.Tensor

    @classmethod
    def of(cls, optimizer: th.optim.Optimizer) -> AdamTensors:
        """
        The tensors of an Adam optimiser's single parameter group, its state created first where missing (zero
        moments and step counter, as ``torch.optim.Adam`` creates them at its first step).

        :param optimizer: An optimiser that :func:`unsupported_adam` accepts.
        """
        group = optimizer.param_groups[0]
        params = list(group["params"])
        for param in params:
            if not optimizer.state[param]:
                optimizer.state[param].update(_initial_state(param, group))
        states = [optimizer.state[param] for param in params]
        lr = th.as_tensor(group["lr"], dtype=th.float32, device=params[0].device).detach().clone()
        return cls(
            params,
            [state["exp_avg"] for state in states],
            [state["exp_avg_sq"] for state in states],
            [state["step"] for state in states],
            lr,
        )


def _initial_state(param: th.Tensor, group: dict) -> dict[str, th.Tensor]:
    """Adam's state before its first step, with the step counter's dtype and device as torch chooses them."""
    on_device = bool(group.get("fused") or group.get("capturable"))
    dtype = th.float64 if th.get_default_dtype() == th.float64 and not group.get("fused") else th.float32
    return {
        "step": th.zeros((), dtype=dtype, device=param.device if on_device else "cpu"),
        "exp_avg": th.zeros_like(param, memory_format=th.preserve_format),
        "exp_avg_sq": th.zeros_like(param, memory_format=th.preserve_format),
    }


@th.no_grad()
def adam_step_(tensors: AdamTensors, grads: list[th.Tensor | None], settings: AdamSettings) -> None:
    """
    One Adam step in place, the update of ``torch.optim.Adam`` (parameters without a gradient are skipped, as
    there). The bias corrections are computed in float64 from the step counters.

    :param tensors: Parameters, moments, step counters and learning rate.
    :param grads: One gradient per parameter (``None``: the parameter is left as it is).
    :param settings: The optimiser's hyperparameters.
    """
    kept = [i for i, grad in enumerate(grads) if grad is not None]
    if not kept:
        return
    params = [tensors.params[i] for i in kept]
    exp_avgs = [tensors.exp_avgs[i] for i in kept]
    exp_avg_sqs = [tensors.exp_avg_sqs[i] for i in kept]
    steps = [tensors.steps[i] for i in kept]
    gradients = [grads[i] for i in kept]
    if settings.weight_decay != 0.0:
        if settings.decoupled_weight_decay:
            th._foreach_mul_(params, 1.0 - tensors.lr * settings.weight_decay)
        else:
            gradients = th._foreach_add(gradients, params, alpha=settings.weight_decay)
    th._foreach_add_(steps, 1.0)
    th._foreach_lerp_(exp_avgs, gradients, 1.0 - settings.beta1)
    th._foreach_mul_(exp_avg_sqs, settings.beta2)
    th._foreach_addcmul_(exp_avg_sqs, gradients, gradients, value=1.0 - settings.beta2)
    lr = tensors.lr.double()
    step_sizes, denominators = [], []
    for step, exp_avg_sq in zip(steps, exp_avg_sqs):
        step = step.double()
        step_sizes.append((lr / (1.0 - settings.beta1**step)).to(exp_avg_sq.dtype))
        correction = (1.0 - settings.beta2**step).sqrt().to(exp_avg_sq.dtype)
        denominators.append(exp_avg_sq.sqrt() / correction + settings.eps)
    updates = th._foreach_div(exp_avgs, denominators)
    th._foreach_mul_(updates, step_sizes)
    th._foreach_sub_(params, updates)
