"""Optional ``torch.compile`` of POMP's two update losses (``POMP(..., compile_updates=True)``).

POMP does 2 x N_p network updates per environment step, and on CPU a large part of each update is the fixed
cost of its hundreds of small tensor ops (dispatch, autograd bookkeeping), not arithmetic. Compiling the critic
loss and the MAAC actor loss (forward and, through AOTAutograd, backward) with inductor fuses the elementwise
ops around the matmuls and removes most of that cost (``docs/results.md`` has the measurements).

Compiled losses are the same functions as the eager ones: inductor runs with ``fallback_random=True``, so
the random draws (policy noise, model noise, elite assignment) come from torch's global generator in the
same order as in eager mode, and a seeded compiled run equals a seeded eager run up to float rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sb3_pomp.torch_compile import INDUCTOR_OPTIONS, CompiledFunction

__all__ = ["INDUCTOR_OPTIONS", "CompiledLoss", "update_losses"]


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
            remedy="Pass compile_updates=False to train in eager mode (same results, slower updates).",
            first_call_note=" (a one-off compile at the first update, see docs/results.md).",
        )


def update_losses(
    critic_loss: Callable[..., Any], actor_loss: Callable[..., Any], compile_updates: bool
) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """
    The critic and actor loss functions POMP's updates call: the eager ones, or compiled ones.

    :param critic_loss: Eager critic loss.
    :param actor_loss: Eager actor loss.
    :param compile_updates: Compile both with ``torch.compile``.
    :return: ``(critic_loss, actor_loss)`` callables with the eager functions' signatures.
    """
    if not compile_updates:
        return critic_loss, actor_loss
    return CompiledLoss(critic_loss, "critic loss"), CompiledLoss(actor_loss, "MAAC actor loss")
