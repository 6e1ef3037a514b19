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

import logging
from collections.abc import Callable
from typing import Any

import torch as th

logger = logging.getLogger(__name__)

#: Inductor options of the compiled losses: eager random streams (reproducible, equal to eager mode).
INDUCTOR_OPTIONS = {"fallback_random": True}

_HINT = (
    "torch.compile needs a working C++ compiler on CPU (gcc/clang, e.g. `apt install g++`) or Triton on CUDA, "
    "and a Python version that your torch's Dynamo supports. Pass compile_updates=False to train in eager mode "
    "(same results, slower updates)."
)


class CompiledLoss:
    """
    A loss function compiled with ``torch.compile`` on first call, with an error a user can act on if the
    compiler stack fails (the eager function is never substituted silently).

    :param fn: The eager loss function (e.g. :func:`sb3_pomp.pomp.losses.maac_actor_loss`).
    :param name: Name used in log and error messages.
    """

    def __init__(self, fn: Callable[..., Any], name: str) -> None:
        self.name = name
        self._compiled = th.compile(fn, options=dict(INDUCTOR_OPTIONS))
        self._n_calls = 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self._n_calls == 0:
            logger.info(
                "POMP: compiling the %s with torch.compile (a one-off compile at the first update, "
                "see docs/results.md).",
                self.name,
            )
        self._n_calls += 1
        try:
            return self._compiled(*args, **kwargs)
        except Exception as error:
            if not type(error).__module__.startswith(("torch._dynamo", "torch._inductor")):
                raise
            cause = getattr(error, "inner_exception", None) or error  # BackendCompilerFailed wraps the cause
            lines = str(cause).strip().splitlines() or [""]
            raise RuntimeError(
                f"POMP(compile_updates=True): torch.compile failed on the {self.name} "
                f"({type(cause).__name__}: {lines[0][:300]}). {_HINT}"
            ) from error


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
