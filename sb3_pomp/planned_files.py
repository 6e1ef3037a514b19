"""
The file of a :class:`~sb3_pomp.planned.PlannedAgent`: what its zip holds, writing it, reading it, and the one
place where its older contents meet today's.

The zip holds ``planned_agent.json`` (the planning settings, the ensemble's constructor arguments and its
trainer's), ``dynamics.pth`` (the ensemble's state dict), ``termination.pth`` (a learned termination rule's) and,
when the agent is not referenced by the path of its own zip, the agent itself as ``agent.zip``.
"""

from __future__ import annotations

import importlib
import io
import json
import pathlib
import tempfile
import zipfile
from typing import Any, NamedTuple

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_settings import ModelSettings

__all__ = ["SAVE_FORMAT", "PlannedFile", "ensemble_config", "load_agent", "read", "saved_model", "write"]

#: Format version of :meth:`PlannedAgent.save` files: 2 since the decision rule's settings are saved as one
#: ``"decision"`` entry (format 1 had ``conservative_coef``, ``entropy_bonus``, ``uncertainty_coef`` and
#: ``terminal_action`` at the top level; :func:`read` converts them).
SAVE_FORMAT = 2

#: The decision rule's settings at the top level of a format 1 file.
_FORMAT_1_DECISION_KEYS = ("conservative_coef", "entropy_bonus", "uncertainty_coef", "terminal_action")

#: The ensemble's constructor arguments saved with its state dict (its trainer's go under ``"trainer"``).
ENSEMBLE_FIELDS = ("obs_dim", "action_dim", "n_members", "n_elites", "hidden_sizes", "standardize_targets")


class PlannedFile(NamedTuple):
    """What a PlannedAgent zip holds."""

    settings: dict[str, Any]
    dynamics_state: dict[str, th.Tensor]
    termination_state: dict[str, th.Tensor] | None
    agent_zip: bytes | None


def ensemble_config(ensemble: ProbabilisticEnsemble) -> dict[str, Any]:
    """The constructor arguments of ``ensemble`` (for saving it with its state dict)."""
    if type(ensemble.activation) is not th.nn.SiLU:
        raise ValueError("PlannedAgent.save: only ensembles with the default SiLU activation can be saved.")
    config = {name: getattr(ensemble, name) for name in ENSEMBLE_FIELDS}
    config["hidden_sizes"] = list(config["hidden_sizes"])
    return config


def _state_bytes(module: th.nn.Module) -> bytes:
    buffer = io.BytesIO()
    th.save({k: v.cpu() for k, v in module.state_dict().items()}, buffer)
    return buffer.getvalue()


def write(
    path: pathlib.Path,
    settings: dict[str, Any],
    dynamics: ProbabilisticEnsemble,
    termination_model: th.nn.Module | None,
    agent: BaseAlgorithm | None,
) -> None:
    """
    Write the zip atomically (a temporary file, then a rename).

    :param path: Target file.
    :param settings: ``planned_agent.json``'s content.
    :param dynamics: The fitted ensemble.
    :param termination_model: A learned termination rule, or ``None``.
    :param agent: The agent to embed, or ``None`` when the settings reference its zip.
    """
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w") as archive:
        archive.writestr("planned_agent.json", json.dumps(settings, indent=1))
        archive.writestr("dynamics.pth", _state_bytes(dynamics))
        if termination_model is not None:
            archive.writestr("termination.pth", _state_bytes(termination_model))
        if agent is not None:
            agent_zip = io.BytesIO()
            agent.save(agent_zip)
            archive.writestr("agent.zip", agent_zip.getvalue())
    tmp.replace(path)


def read(path: str | pathlib.Path) -> PlannedFile:
    """
    Read a zip written by :func:`write`.

    :raises ValueError: When its format is not one this code reads (files of format 1 are converted).
    """
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        settings = json.loads(archive.read("planned_agent.json"))
        state = th.load(io.BytesIO(archive.read("dynamics.pth")), weights_only=True)
        learned = (
            th.load(io.BytesIO(archive.read("termination.pth")), weights_only=True)
            if "termination.pth" in names
            else None
        )
        embedded = archive.read("agent.zip") if "agent.zip" in names else None
    version = settings.get("format")
    if version not in (1, SAVE_FORMAT):
        raise ValueError(
            f"PlannedAgent.load: {path} has format {version}; this sb3_pomp reads formats 1 to {SAVE_FORMAT}"
            + (": upgrade sb3_pomp." if isinstance(version, int) and version > SAVE_FORMAT else ".")
        )
    if version == 1:
        settings["decision"] = {key: settings.pop(key) for key in _FORMAT_1_DECISION_KEYS if key in settings}
        settings["format"] = SAVE_FORMAT
    return PlannedFile(settings, state, learned, embedded)


def load_agent(file: PlannedFile, path: str | pathlib.Path, device: th.device | str) -> BaseAlgorithm:
    """
    The agent a file plans for: embedded in it, else from the zip its settings reference.

    :raises FileNotFoundError: When the referenced zip is missing.
    """
    module, _, name = file.settings["agent_class"].partition(":")
    agent_cls = getattr(importlib.import_module(module), name)
    if file.agent_zip is not None:
        with tempfile.TemporaryDirectory() as tmp:
            embedded = pathlib.Path(tmp) / "agent.zip"
            embedded.write_bytes(file.agent_zip)
            return agent_cls.load(embedded, device=device)
    agent_path = file.settings["agent_path"]
    if agent_path is not None and pathlib.Path(agent_path).exists():
        return agent_cls.load(agent_path, device=device)
    raise FileNotFoundError(
        f"PlannedAgent.load: the agent zip {agent_path} referenced by {path} is missing; pass agent=."
    )


def saved_model(file: PlannedFile) -> tuple[ProbabilisticEnsemble, ModelSettings]:
    """
    The fitted ensemble of a file and the settings of its trainer, older contents converted: files saved before
    issue 14 hold the training arguments in the ensemble's config, later ones apart; trainer configs saved before
    ``holdout_metric`` existed were refit by the MSE-scored rule, and keep it.
    """
    config = dict(file.settings["ensemble"])
    obs_dim, action_dim = config.pop("obs_dim"), config.pop("action_dim")
    trainer = {"holdout_metric": "mse", **file.settings.get("trainer", {})}
    model = ModelSettings().replace({**config, **trainer})
    ensemble = model.ensemble(obs_dim, action_dim)
    ensemble.load_state_dict(file.dynamics_state)
    return ensemble, model
