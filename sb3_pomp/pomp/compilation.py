"""
Optional ``torch.compile`` of POMP's updates: ``POMP(..., compile_updates=...)``.

POMP does 2 x N_p network updates per environment step, and on CPU a large part of each update is the fixed
cost of its hundreds of small tensor ops (dispatch, autograd bookkeeping), not arithmetic. Two scopes:

* ``compile_updates=True`` (or ``"losses"``): the critic loss and the MAAC actor loss are compiled (forward and,
  through AOTAutograd, backward) with inductor, which fuses the elementwise ops around the matmuls; the
  backward passes run through autograd's engine and the optimiser steps, the temperature step and the Polyak
  update stay eager.
* ``compile_updates="update"``: the whole update (:func:`sb3_pomp.pomp.update.pomp_update`: both losses, both
  gradients, gradient clipping, the Adam steps of critic, actor and temperature, the target update) is one
  compiled graph per update. Dynamo traces ``torch.autograd.grad`` into the graph
  (``torch._dynamo.config.trace_autograd_ops``, switched on for these calls only) and Adam runs as foreach ops
  on the optimisers' own state (:mod:`sb3_pomp.pomp.adam`). It needs Adam or AdamW optimisers.

Both are the same computation as the eager one: inductor runs with ``fallback_random=True``, so the random
draws (policy noise, model noise, elite assignment) come from torch's global generator in the same order as in
eager mode, and a seeded compiled run equals a seeded eager run up to float rounding (``docs/results.md`` has
the measurements).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch._dynamo

from sb3_pomp.torch_compile import INDUCTOR_OPTIONS, CompiledFunction

__all__ = ["COMPILE_MODES", "INDUCTOR_OPTIONS", "CompiledLoss", "CompiledUpdate", "compile_scope", "update_losses"]

#: The values of ``compile_updates`` besides ``False`` and ``True`` (``True`` is ``"losses"``).
COMPILE_MODES = ("losses", "update")

#: Where to turn for an eager run, the end of every compile error's advice.
_EAGER_REMEDY = "Pass compile_updates=False to train in eager mode (same results, slower updates)."


def compile_scope(compile_updates: Any) -> str | None:
    """
    What ``compile_updates`` compiles: ``"eager"`` (nothing), ``"losses"`` or ``"update"``; ``None`` for a value
    that is none of ``False``, ``True``, ``"losses"``, ``"update"``.

    :param compile_updates: The agent's ``compile_updates`` (zips saved before the ``"update"`` mode hold a bool).
    """
    if isinstance(compile_updates, (bool, np.bool_)):
        return "losses" if compile_updates else "eager"
    if isinstance(compile_updates, str) and compile_updates in COMPILE_MODES:
        return compile_updates
    return None


class CompiledLoss(CompiledFunction):
    """
    A loss function compiled with ``torch.compile`` on first call (:class:`sb3_pomp.torch_compile.CompiledFunction`
    with POMP's messages): a compiler failure raises an error that names ``compile_updates=False``.

    :param fn: The eager loss function (e.g. :func:`sb3_pomp.pomp.losses.maac_actor_loss`).
    :param name: Name used in log and error messages.
    """

    def __init__(self, fn: Callable[..., Any], name: str) -> None:
        super().__init__(
            fn,
            name,
            owner="POMP(compile_updates=True)",
            remedy=_EAGER_REMEDY,
            first_call_note=" (a one-off compile at the first update, see docs/results.md).",
        )


class CompiledUpdate(CompiledFunction):
    """
    A whole update (e.g. :func:`sb3_pomp.pomp.update.pomp_update`) compiled with ``torch.compile`` on first call,
    with ``torch.autograd.grad`` traced into its graph; a compiler failure raises an error that names
    ``compile_updates=True`` and ``False``.

    :param fn: The eager update function.
    :param name: Name used in log and error messages.
    :raises RuntimeError: This torch's Dynamo cannot trace ``torch.autograd.grad``.
    """

    def __init__(self, fn: Callable[..., Any], name: str = "whole update") -> None:
        if not hasattr(torch._dynamo.config, "trace_autograd_ops"):
            raise RuntimeError(
                f"POMP(compile_updates='update') needs a torch whose Dynamo traces torch.autograd.grad "
                f"(torch._dynamo.config.trace_autograd_ops, present in torch 2.13); torch {torch.__version__} has "
                "none. Pass compile_updates=True to compile the losses only."
            )
        super().__init__(
            fn,
            name,
            owner="POMP(compile_updates='update')",
            remedy=f"Pass compile_updates=True to compile the losses only. {_EAGER_REMEDY}",
            first_call_note=" (a one-off compile at the first update, see docs/results.md).",
            dynamo_config={"trace_autograd_ops": True},
        )


def update_losses(
    critic_loss: Callable[..., Any], actor_loss: Callable[..., Any], compile_losses: bool
) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """
    The critic and actor loss functions POMP's eager update loop calls: the eager ones, or compiled ones.

    :param critic_loss: Eager critic loss.
    :param actor_loss: Eager actor loss.
    :param compile_losses: Compile both with ``torch.compile``.
    :return: ``(critic_loss, actor_loss)`` callables with the eager functions' signatures.
    """
    if not compile_losses:
        return critic_loss, actor_loss
    return CompiledLoss(critic_loss, "critic loss"), CompiledLoss(actor_loss, "MAAC actor loss")
