"""
``torch.compile`` with an error a user can act on: the one wrapper behind POMP's ``compile_updates=True``
(:mod:`sb3_pomp.pomp.compilation`) and D3P's ``compile=True`` (:class:`sb3_pomp.planning.D3PPlanner`).

Compiled functions are the same functions as the eager ones: inductor runs with ``fallback_random=True``, so
random draws come from torch's generator in the same order as in eager mode, and a seeded compiled call equals
a seeded eager call up to float rounding. If the compiler stack fails (no C++ compiler, a Python version Dynamo
does not support, an inductor bug), the call raises a :class:`RuntimeError` that names the fix; the eager
function is never substituted silently.

Inference graphs (no autograd outside the compiled function, as in D3P's planning) can also go through
:class:`SharedSubexpressions`, which computes repeated identical pure ops once: inductor merges them only in
the graphs AOTAutograd partitions for a backward pass, not in inference graphs.

A compile ``mode`` (``torch.compile``'s: ``"reduce-overhead"`` replays the compiled graphs as CUDA graphs on a
CUDA device) is applied through inductor's options of that mode (``torch._inductor.list_mode_options``), merged
with the options above (``torch.compile`` takes a mode or options, not both). CUDA graphs apply only on CUDA;
on CPU inductor skips them and the mode compiles as the default one.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Mapping
from typing import Any

import torch as th
import torch._dynamo
from torch._inductor.custom_graph_pass import CustomGraphPass, get_hash_for_files

logger = logging.getLogger(__name__)

#: Inductor options of every compiled function: eager random streams (reproducible, equal to eager mode).
INDUCTOR_OPTIONS = {"fallback_random": True}

#: What the compiler stack needs, the start of every compile error's advice.
TOOLCHAIN_HINT = (
    "torch.compile needs a working C++ compiler on CPU (gcc/clang, e.g. `apt install g++`) or Triton on CUDA, "
    "and a Python version that your torch's Dynamo supports."
)

#: C++ compilers looked for by :func:`find_cpp_compiler` (after ``$CXX``): inductor's default on Linux and others.
CPP_COMPILERS = ("g++", "c++", "clang++")


def find_cpp_compiler(environ: Mapping[str, str] | None = None) -> str | None:
    """
    The path of the C++ compiler that ``torch.compile`` would use on CPU: ``$CXX`` if it is on the ``PATH``, else
    the first of :data:`CPP_COMPILERS`; ``None`` when there is none (compiled updates would then fail).

    :param environ: The environment to read ``CXX`` and ``PATH`` from (default: ``os.environ``).
    """
    environ = os.environ if environ is None else environ
    candidates = [environ["CXX"]] if environ.get("CXX") else []
    for name in [*candidates, *CPP_COMPILERS]:
        found = shutil.which(name, path=environ.get("PATH"))
        if found:
            return found
    return None


class SharedSubexpressions(CustomGraphPass):
    """
    Common-subexpression elimination on inductor's post-grad graph (a ``post_grad_custom_post_pass``): a
    call of a pure aten op with the same arguments as an earlier one is replaced by that earlier result.

    Random ops, ops that mutate their inputs and ``empty``-like allocations are never merged, and nor are ops
    whose results are outputs of the graph (so that two outputs never come to share storage). The graph is
    functional at that stage, so a merged call gives exactly the value it would have computed.
    """

    def __call__(self, graph: th.fx.Graph) -> None:
        seen: dict[tuple[Any, ...], th.fx.Node] = {}
        for node in list(graph.nodes):
            target = node.target
            if node.op != "call_function" or not isinstance(target, th._ops.OpOverload):
                continue
            if (
                th.Tag.nondeterministic_seeded in target.tags
                or target._schema.is_mutable
                or "empty" in target.name()
                or any(user.op == "output" for user in node.users)
            ):
                continue
            key = (target, _cse_key(node.args), _cse_key(node.kwargs))
            if key in seen:
                node.replace_all_uses_with(seen[key])
                graph.erase_node(node)
            else:
                seen[key] = node

    def uuid(self) -> bytes:
        return get_hash_for_files((__file__,))


def _cse_key(value: Any) -> Any:
    """A hashable key of an op argument: nodes by identity, containers element-wise, constants by type and repr."""
    if isinstance(value, th.fx.Node):
        return ("node", value)
    if isinstance(value, (list, tuple)):
        return tuple(_cse_key(v) for v in value)
    if isinstance(value, dict):
        return tuple(sorted((str(k), _cse_key(v)) for k, v in value.items()))
    return (type(value).__name__, repr(value))


def compile_modes() -> tuple[str, ...]:
    """The ``torch.compile`` modes this torch knows (``"default"``, ``"reduce-overhead"``, ``"max-autotune"``, ...)."""
    from torch._inductor import list_mode_options

    return tuple(list_mode_options())


def mode_options(mode: str | None) -> dict[str, Any]:
    """
    Inductor's options of a ``torch.compile`` mode.

    :param mode: A mode of :func:`compile_modes`, or ``None`` (the default mode: no options).
    :return: The options the mode sets (e.g. ``{"triton.cudagraphs": True}`` for ``"reduce-overhead"``).
    :raises ValueError: For a mode this torch does not know.
    """
    if mode is None:
        return {}
    modes = compile_modes()
    if mode not in modes:
        raise ValueError(f"unknown torch.compile mode {mode!r}; choose one of {modes} (or None)")
    from torch._inductor import list_mode_options

    return dict(list_mode_options(mode))


class CompiledFunction:
    """
    A function compiled with ``torch.compile`` on first call, with an error a user can act on if the compiler
    stack fails (the eager function is never substituted silently).

    :param fn: The eager function.
    :param name: Name used in log and error messages (e.g. ``"MAAC actor loss"``).
    :param owner: Who asked for the compilation, the start of the error message (e.g.
        ``"POMP(compile_updates=True)"``).
    :param remedy: How to run without compiling, the end of the error message (e.g. ``"Pass
        compile_updates=False to train in eager mode."``).
    :param first_call_note: Logged (info) at the first call, after ``"<owner>: compiling the <name>"``.
    :param shared_subexpressions: Merge repeated pure ops of the compiled graphs (:class:`SharedSubexpressions`;
        for functions that run without autograd).
    :param mode: ``torch.compile``'s mode (:func:`mode_options`; ``None``: the default). With
        ``"reduce-overhead"`` or ``"max-autotune"`` the graphs run as CUDA graphs on CUDA (:attr:`cudagraphs`):
        the caller marks each new step (``torch.compiler.cudagraph_mark_step_begin``) and copies the outputs it
        keeps past the next step.
    :param dynamo_config: ``torch._dynamo.config`` settings in force during every call (so during every
        compilation and recompilation, and nowhere else in the process), e.g. ``{"trace_autograd_ops": True}``.
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        name: str,
        owner: str,
        remedy: str,
        first_call_note: str = "",
        shared_subexpressions: bool = False,
        mode: str | None = None,
        dynamo_config: dict[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.owner = owner
        self.remedy = remedy
        self.first_call_note = first_call_note
        options: dict[str, Any] = {**INDUCTOR_OPTIONS, **mode_options(mode)}
        self.mode = mode
        #: Whether the mode replays the compiled graphs as CUDA graphs (on a CUDA device).
        self.cudagraphs = bool(options.get("triton.cudagraphs", False))
        if shared_subexpressions:
            options["post_grad_custom_post_pass"] = SharedSubexpressions()
        self._compiled = th.compile(fn, options=options)
        self._dynamo_config = dict(dynamo_config or {})
        self._n_calls = 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self._n_calls == 0:
            logger.info("%s: compiling the %s with torch.compile%s", self.owner, self.name, self.first_call_note)
        self._n_calls += 1
        try:
            if not self._dynamo_config:
                return self._compiled(*args, **kwargs)
            with torch._dynamo.config.patch(self._dynamo_config):
                return self._compiled(*args, **kwargs)
        except Exception as error:
            if not type(error).__module__.startswith(("torch._dynamo", "torch._inductor")):
                raise
            cause = getattr(error, "inner_exception", None) or error  # BackendCompilerFailed wraps the cause
            lines = str(cause).strip().splitlines() or [""]
            raise RuntimeError(
                f"{self.owner}: torch.compile failed on the {self.name} "
                f"({type(cause).__name__}: {lines[0][:300]}). {TOOLCHAIN_HINT} {self.remedy}"
            ) from error
