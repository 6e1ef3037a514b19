"""
Hub sharing for POMP agents, and shims for the current Hub tools.

``python -m rl_zoo3.push_to_hub`` / ``python -m rl_zoo3.load_from_hub`` of rl_zoo3 2.9.2 do not work with the
current ``sb3-team-hf-integration`` (3.2) / ``huggingface_hub`` releases. :func:`install_shims` fixes exactly
these points, and only where the installed versions still have the problem (each shim checks first):

1. ``rl_zoo3.push_to_hub`` imports ``generate_metadata`` from ``huggingface_sb3.push_to_hub``, which 3.2
   renamed to ``_generate_metadata`` (returning a ``ModelCardData`` instead of a dict): pushing fails with
   ``ImportError``. The shim adds ``generate_metadata`` returning the dict rl_zoo3 passes to
   ``metadata_save``.
2. ``rl_zoo3.load_from_hub`` treats a missing optional file (``vec_normalize.pkl``, absent for agents trained
   without ``VecNormalize``) by catching ``requests.exceptions.HTTPError``; ``huggingface_hub`` >= 1.0
   raises ``RemoteEntryNotFoundError``, which no longer derives from it, so every download of an agent
   without ``VecNormalize`` fails. The shim re-raises a missing-file error from ``huggingface_sb3.load_from_hub``
   as :class:`HubFileNotFoundError`, which is both.
3. ``huggingface_sb3``'s replay video calls an ``ffmpeg`` executable on ``PATH`` (failing silently without
   one). When there is none, the ``ffmpeg`` bundled with ``imageio-ffmpeg`` is put on ``PATH`` for that call.

For POMP agents (other algorithms are untouched), the evaluation step also records the decision-time planner
and its settings in ``results.json``, the model card metadata gets ``pomp`` / planner tags, and the model card
gets a "POMP with the D3P planner" section with those settings (``metadata_save`` is wrapped for that: it is
the last step rl_zoo3's ``push_to_hub`` takes on the card, and the wrapper only acts right after a POMP agent
was evaluated for the Hub in the same process).

The tests in ``tests/test_zoo.py`` fail when an upstream release fixes one of these, so that the shim can go.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import sys
import tempfile
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "HubFileNotFoundError",
    "describe_pomp",
    "install_shims",
    "patch_rl_zoo3_load_from_hub",
    "pomp_card_section",
]

_SHIM_ATTR = "_sb3_pomp_shim"
#: Set by the evaluation wrapper, read by the metadata shim (both run in ``package_to_hub``).
_last_pomp_description: dict[str, Any] | None = None


def _hf_push_module() -> types.ModuleType | None:
    """``huggingface_sb3.push_to_hub`` the module (the package attribute of that name is the function)."""
    try:
        import huggingface_sb3  # noqa: F401
    except ImportError:
        return None
    return sys.modules.get("huggingface_sb3.push_to_hub")


def describe_pomp(model: Any) -> dict[str, Any]:
    """
    The settings that identify a POMP agent on the Hub.

    :param model: A POMP agent.
    :return: JSON-serialisable description (algorithm, planner and its settings, model-based settings).
    """
    planner_kwargs = {
        k: v if isinstance(v, (bool, int, float, str, type(None))) else repr(v)
        for k, v in dict(getattr(model, "planner_kwargs", {}) or {}).items()
    }
    return {
        "algorithm": "POMP",
        "planner": getattr(model, "planner", None),
        "planner_kwargs": planner_kwargs,
        "decision": model.decision.as_dict(),
        "horizon": int(model.horizon),
        "n_policy_updates": None if model.n_policy_updates is None else int(model.n_policy_updates),
        # SB3's updates per train() call when given instead of n_policy_updates (-1 in POMP's own mode).
        "gradient_steps": int(model.gradient_steps),
        "n_ensemble": int(model.n_ensemble),
        "n_elites": int(model.n_elites),
        "model_train_freq": int(model.model_train_freq),
        "real_ratio": float(model.real_ratio),
    }


def _is_pomp(model: Any) -> bool:
    from sb3_pomp import POMP

    return isinstance(model, POMP)


# ---------------------------------------------------------------------------------------------- push side
def _make_generate_metadata(module: types.ModuleType) -> Any:
    new_style = module._generate_metadata

    def generate_metadata(model_name: str, env_id: str, mean_reward: float, std_reward: float) -> dict[str, Any]:
        """Model card metadata as a dict (the pre-3.x ``huggingface_sb3`` API rl_zoo3 2.9.2 imports)."""
        metadata = new_style(model_name, env_id, mean_reward, std_reward).to_dict()
        if model_name == "POMP":
            tags = list(metadata.get("tags", []))
            extra = ["pomp", "model-based-reinforcement-learning", "sb3-pomp"]
            planner = (_last_pomp_description or {}).get("planner")
            if planner:
                extra.append(str(planner))
            metadata["tags"] = tags + [t for t in extra if t not in tags]
        return metadata

    setattr(generate_metadata, _SHIM_ATTR, True)
    return generate_metadata


def _wrap_evaluate_agent(original: Any) -> Any:
    @functools.wraps(original)
    def _evaluate_agent(
        model: Any, eval_env: Any, n_eval_episodes: int, is_deterministic: bool, local_path: Path
    ) -> tuple[float, float]:
        global _last_pomp_description
        result = original(model, eval_env, n_eval_episodes, is_deterministic, local_path)
        if _is_pomp(model):
            # The evaluation above ran through model.predict, i.e. with the agent's planner (if it has one).
            _last_pomp_description = describe_pomp(model)
            path = Path(local_path) / "results.json"
            if path.is_file():
                data = json.loads(path.read_text())
                data.update(_last_pomp_description)
                path.write_text(json.dumps(data))
        return result

    setattr(_evaluate_agent, _SHIM_ATTR, True)
    return _evaluate_agent


@contextlib.contextmanager
def _ffmpeg_on_path() -> Iterator[None]:
    """Put imageio-ffmpeg's bundled binary on ``PATH`` as ``ffmpeg`` when there is no ``ffmpeg`` already."""
    if shutil.which("ffmpeg") is not None:
        yield
        return
    try:
        import imageio_ffmpeg

        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed / no binary for this platform: leave things as they are
        yield
        return
    old_path = os.environ.get("PATH", "")
    with tempfile.TemporaryDirectory(prefix="sb3_pomp_ffmpeg_") as tmp:
        link = Path(tmp) / ("ffmpeg.exe" if os.name == "nt" else "ffmpeg")
        try:
            link.symlink_to(exe)
        except OSError:
            shutil.copy(exe, link)
        os.environ["PATH"] = tmp + os.pathsep + old_path
        try:
            yield
        finally:
            os.environ["PATH"] = old_path


def _wrap_generate_replay(original: Any) -> Any:
    @functools.wraps(original)
    def _generate_replay(*args: Any, **kwargs: Any) -> Any:
        with _ffmpeg_on_path():
            return original(*args, **kwargs)

    setattr(_generate_replay, _SHIM_ATTR, True)
    return _generate_replay


_CARD_ANCHOR = "## Usage (with SB3 RL Zoo)"


def pomp_card_section(description: dict[str, Any]) -> str:
    """
    The model card section describing a POMP agent and its decision-time planner.

    :param description: Output of :func:`describe_pomp`.
    :return: Markdown text.
    """
    planner = description.get("planner")
    if planner:
        planner_text = (
            f"Its actions are planned at decision time with the **{str(planner).upper()}** planner\n"
            "(evaluation: the policy's mean action sequence as the initial plan, the conservative term, the best\n"
            "candidate); the evaluation in `results.json` ran with the planner on."
        )
    else:
        planner_text = "It acts with the policy alone (no decision-time planner)."
    title = f"## POMP with the {str(planner).upper()} planner" if planner else "## POMP (no planner)"
    rows = [("planner", planner)]
    rows += [(f"`{key}`", value) for key, value in sorted(description.get("planner_kwargs", {}).items())]
    if planner:
        rows += [(f"`decision.{key}`", value) for key, value in sorted(description.get("decision", {}).items())]
    # The update rate: POMP's n_policy_updates, or SB3's gradient_steps when that was given instead.
    update_rate = "gradient_steps" if description.get("n_policy_updates") is None else "n_policy_updates"
    rows += [
        (key, description.get(key))
        for key in ("horizon", update_rate, "n_ensemble", "n_elites", "model_train_freq", "real_ratio")
    ]
    table = "\n".join(f"| {key} | {value} |" for key, value in rows)
    return f"""{title}

This agent is **POMP** (Policy Optimization with Model Planning, from *Making Better Decision by Directly
Planning in Continuous Control*, ICLR 2023) trained with the `sb3_pomp` plugin: a probabilistic ensemble model
of dynamics and reward, a SAC-style twin critic, and a policy trained with the MAAC loss through the model.
{planner_text}

| setting | value |
|---|---|
{table}

The commands below need the plugin next to the RL Zoo: `pip install "sb3_pomp[zoo]"` (it registers
`--algo pomp` with every `rl_zoo3` script).

"""


def _wrap_metadata_save(original: Any) -> Any:
    @functools.wraps(original)
    def metadata_save(local_path: Any, data: dict[str, Any]) -> Any:
        global _last_pomp_description
        result = original(local_path, data)
        description = _last_pomp_description
        index = (data or {}).get("model-index") or [{}]
        if description is not None and index[0].get("name") == "POMP":
            _last_pomp_description = None
            path = Path(local_path)
            text = path.read_text(encoding="utf-8")
            section = pomp_card_section(description)
            if _CARD_ANCHOR in text:
                text = text.replace(_CARD_ANCHOR, section + _CARD_ANCHOR, 1)
            else:
                text = text.rstrip("\n") + "\n\n" + section
            path.write_text(text, encoding="utf-8")
        return result

    setattr(metadata_save, _SHIM_ATTR, True)
    return metadata_save


# ---------------------------------------------------------------------------------------------- load side
try:
    from huggingface_hub.errors import EntryNotFoundError as _EntryNotFoundError
    from requests.exceptions import HTTPError as _RequestsHTTPError
except ImportError:  # pragma: no cover - rl_zoo3 needs both
    _EntryNotFoundError = _RequestsHTTPError = None  # type: ignore[assignment,misc]
    HubFileNotFoundError: type[Exception] | None = None
else:

    class HubFileNotFoundError(_RequestsHTTPError, _EntryNotFoundError):  # type: ignore[no-redef]
        """A file missing from a Hub repository: a ``requests.exceptions.HTTPError`` (what rl_zoo3 2.9.2
        catches) and a ``huggingface_hub`` ``EntryNotFoundError`` (what current code catches)."""


def _needs_http_error_shim() -> bool:
    if HubFileNotFoundError is None:
        return False
    from huggingface_hub.errors import RemoteEntryNotFoundError

    return not issubclass(RemoteEntryNotFoundError, _RequestsHTTPError)


def _wrap_load_from_hub(original: Any) -> Any:
    assert HubFileNotFoundError is not None

    @functools.wraps(original)
    def load_from_hub(repo_id: str, filename: str) -> str:
        try:
            return original(repo_id, filename)
        except _EntryNotFoundError as exc:
            if isinstance(exc, _RequestsHTTPError):
                raise
            raise HubFileNotFoundError(f"{filename} not found in {repo_id}: {exc}") from exc

    setattr(load_from_hub, _SHIM_ATTR, True)
    return load_from_hub


def patch_rl_zoo3_load_from_hub(module: types.ModuleType) -> None:
    """Point an already imported ``rl_zoo3.load_from_hub`` module at the shimmed ``load_from_hub``."""
    import huggingface_sb3

    current = getattr(module, "load_from_hub", None)
    if current is not None and not getattr(current, _SHIM_ATTR, False):
        if getattr(huggingface_sb3.load_from_hub, _SHIM_ATTR, False):
            module.load_from_hub = huggingface_sb3.load_from_hub


def install_shims() -> None:
    """Install the shims described in the module docstring (idempotent; each only where still needed)."""
    module = _hf_push_module()
    if module is None:
        return
    if not hasattr(module, "generate_metadata") and hasattr(module, "_generate_metadata"):
        module.generate_metadata = _make_generate_metadata(module)
    for name, wrap in (("_evaluate_agent", _wrap_evaluate_agent), ("_generate_replay", _wrap_generate_replay)):
        current = getattr(module, name, None)
        if current is not None and not getattr(current, _SHIM_ATTR, False):
            setattr(module, name, wrap(current))

    from huggingface_hub import repocard

    if not getattr(repocard.metadata_save, _SHIM_ATTR, False):
        repocard.metadata_save = _wrap_metadata_save(repocard.metadata_save)
    zoo_push = sys.modules.get("rl_zoo3.push_to_hub")  # imported as a module before register(): rebind there too
    if zoo_push is not None and not getattr(getattr(zoo_push, "metadata_save", None), _SHIM_ATTR, True):
        zoo_push.metadata_save = repocard.metadata_save

    import huggingface_sb3

    if _needs_http_error_shim() and not getattr(huggingface_sb3.load_from_hub, _SHIM_ATTR, False):
        huggingface_sb3.load_from_hub = _wrap_load_from_hub(huggingface_sb3.load_from_hub)
