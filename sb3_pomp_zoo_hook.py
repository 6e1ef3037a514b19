"""
Start-up hook that teaches the RL Zoo (``rl_zoo3``) the ``pomp`` algorithm.

The RL Zoo has no plugin mechanism: its scripts build their ``--algo`` choices from the ``ALGOS`` dict when the
parser is created, before ``--gym-packages`` modules are imported. So ``sb3_pomp`` installs a ``.pth`` file
(``sb3_pomp_zoo_hook.pth``) that runs :func:`install` at interpreter start. :func:`install` only puts a small
finder on ``sys.meta_path``; nothing else happens until a program imports ``rl_zoo3`` (or its
``exp_manager`` / ``hyperparams_opt`` / ``load_from_hub`` / ``push_to_hub`` modules). Right after such a
module has been executed, the finder calls ``sb3_pomp.zoo.register(eager=False)``.

This module must stay standard-library only and cheap to import: it runs in every Python process of the
environment. It never imports torch, Stable-Baselines3, ``sb3_pomp`` or ``rl_zoo3`` itself, and it never
imports ``rl_zoo3.train`` / ``rl_zoo3.enjoy`` (``python -m`` would then run those modules twice).

Set ``SB3_POMP_NO_ZOO_HOOK=1`` to disable the hook (``sb3_pomp.zoo.register()`` still works).
"""

from __future__ import annotations

import _thread
import os
import sys

TYPE_CHECKING = False  # not `typing.TYPE_CHECKING`: importing typing costs ~2 ms at every start-up
if TYPE_CHECKING:
    import types
    from collections.abc import Sequence
    from importlib.machinery import ModuleSpec

__all__ = ["TARGETS", "ZooHookFinder", "install", "uninstall"]

#: Modules after whose execution ``sb3_pomp.zoo.register`` is called.
TARGETS = frozenset(
    {
        "rl_zoo3",
        "rl_zoo3.exp_manager",
        "rl_zoo3.hyperparams_opt",
        "rl_zoo3.load_from_hub",
        "rl_zoo3.push_to_hub",
    }
)


def _on_loaded(fullname: str) -> None:
    """Called after one of :data:`TARGETS` has been executed: register POMP with what is loaded now."""
    import warnings

    try:
        from sb3_pomp.zoo import register
    except Exception as exc:  # sb3_pomp (or one of its dependencies) is broken: never break rl_zoo3 itself.
        warnings.warn(
            f"sb3_pomp: could not import sb3_pomp.zoo after {fullname} was imported ({exc!r}); "
            "`--algo pomp` will not be available.",
            stacklevel=2,
        )
        return
    try:
        register(eager=False)
    except Exception as exc:
        warnings.warn(
            f"sb3_pomp: registering POMP with the RL Zoo failed after {fullname} was imported ({exc!r}); "
            "`--algo pomp` may not be available.",
            stacklevel=2,
        )


class _CallbackLoader:
    """Wraps the real loader of a target module: runs it, then :func:`_on_loaded` (an ``importlib.abc.Loader``
    by duck typing; the ABCs are not imported because ``importlib.abc`` costs ~8 ms at start-up)."""

    def __init__(self, loader: object, fullname: str) -> None:
        self._loader = loader
        self._fullname = fullname

    def create_module(self, spec: ModuleSpec) -> types.ModuleType | None:
        return self._loader.create_module(spec)  # type: ignore[attr-defined]

    def exec_module(self, module: types.ModuleType) -> None:
        # Give the module its real loader back first, so that nothing downstream ever sees this wrapper.
        module.__loader__ = self._loader
        if module.__spec__ is not None:
            module.__spec__.loader = self._loader
        self._loader.exec_module(module)  # type: ignore[attr-defined]
        _on_loaded(self._fullname)

    def __getattr__(self, name: str) -> object:  # get_code, get_source, get_resource_reader, is_package, ...
        return getattr(self._loader, name)


class ZooHookFinder:
    """``sys.meta_path`` finder that only wraps the loaders of :data:`TARGETS` (it never finds anything else)."""

    def __init__(self) -> None:
        self._busy: set[int] = set()  # threads inside find_spec (guards against finders that re-enter)

    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None = None,
        target: types.ModuleType | None = None,
    ) -> ModuleSpec | None:
        thread = _thread.get_ident()
        if fullname not in TARGETS or thread in self._busy:
            return None
        self._busy.add(thread)
        try:
            spec = None
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None:
                    break
        finally:
            self._busy.discard(thread)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        spec.loader = _CallbackLoader(spec.loader, fullname)
        return spec


def _installed() -> ZooHookFinder | None:
    for finder in sys.meta_path:
        if getattr(finder, "_sb3_pomp_zoo_hook", False):
            return finder  # type: ignore[return-value]
    return None


def install() -> None:
    """Put the finder first on ``sys.meta_path`` (idempotent; a no-op with ``SB3_POMP_NO_ZOO_HOOK=1``)."""
    if os.environ.get("SB3_POMP_NO_ZOO_HOOK", "").strip() not in ("", "0"):
        return
    if _installed() is not None:
        return
    finder = ZooHookFinder()
    finder._sb3_pomp_zoo_hook = True  # type: ignore[attr-defined]
    sys.meta_path.insert(0, finder)
    # rl_zoo3 imported before the hook was installed (e.g. `import sb3_pomp_zoo_hook` by hand): register now.
    for name in TARGETS:
        if name in sys.modules:
            _on_loaded(name)
            break


def uninstall() -> None:
    """Remove the finder (already registered algorithms stay registered)."""
    finder = _installed()
    if finder is not None:
        sys.meta_path.remove(finder)
