"""Safety nets of the POMP agent: RNG-state capture for exact resumes, parameter snapshots that undo a
non-finite update, atomic file writes and the checks that give a clear error for a bad model zip."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import random
import uuid
import warnings
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_pomp.buffers import valid_rows


def capture_rng_state(action_space: spaces.Space | None) -> dict[str, Any]:
    """The process-wide random streams a training run draws from (saved in the zip for an exact resume)."""
    # numpy's legacy global RNG: SB3's set_random_seed seeds it and user code may draw from it.
    numpy_state = np.random.get_state()  # noqa: NPY002
    state: dict[str, Any] = {"torch": th.get_rng_state(), "numpy": numpy_state, "random": random.getstate()}
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["cuda"] = th.cuda.get_rng_state_all()
    if action_space is not None:
        state["action_space"] = dict(action_space.np_random.bit_generator.state)
    return state


def restore_rng_state(state: dict[str, Any], action_space: spaces.Space | None) -> None:
    th.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    version, internal, gauss = state["random"]
    random.setstate((version, tuple(internal), gauss))
    cuda = state.get("cuda")
    if cuda is not None and th.cuda.is_available() and len(cuda) == th.cuda.device_count():
        th.cuda.set_rng_state_all(cuda)
    if action_space is not None and state.get("action_space") is not None:
        action_space.np_random.bit_generator.state = state["action_space"]


class TensorSnapshot:
    """Copies of some tensors and of their optimisers' states, to undo a faulty train() call."""

    def __init__(self, tensors: list[th.Tensor], optimizers: list[th.optim.Optimizer]) -> None:
        self.tensors = tensors
        self.optimizers = optimizers
        self.values = [t.detach().clone() for t in tensors]
        self.states = [
            {p: {k: v.clone() if isinstance(v, th.Tensor) else v for k, v in st.items()} for p, st in opt.state.items()}
            for opt in optimizers
        ]

    def current_tensors(self) -> list[th.Tensor]:
        """The live tensors and optimiser moments (not the step counters) that must stay finite."""
        moments = [
            v
            for opt in self.optimizers
            for st in opt.state.values()
            for k, v in st.items()
            if k != "step" and isinstance(v, th.Tensor)
        ]
        return [*self.tensors, *moments]

    @th.no_grad()
    def restore(self) -> None:
        for tensor, value in zip(self.tensors, self.values):
            tensor.copy_(value)
        for opt, state in zip(self.optimizers, self.states):
            opt.state.clear()
            opt.state.update(state)


def all_finite(tensors: list[th.Tensor]) -> bool:
    """Whether every entry of every tensor is finite: fused norms, then a single host synchronisation."""
    tensors = [t.detach() for t in tensors if t.is_floating_point()]
    if not tensors:
        return True
    device = tensors[0].device
    if all(t.device == device for t in tensors) and hasattr(th, "_foreach_norm"):
        norms = th._foreach_norm(tensors)
    else:
        norms = [th.linalg.vector_norm(t) for t in tensors]
    # A norm is NaN/inf iff an entry is (or the weights are so huge that their norm overflows: as bad).
    return bool(th.isfinite(th.stack([n.to(device, th.float32) for n in norms]).sum()))


def atomic_write(path: str | pathlib.Path | io.BufferedIOBase, suffix: str, write: Callable[[Any], None]) -> None:
    """
    Write a file through ``write(file_object)`` into a temporary file next to the target, then rename it over
    the target (``os.replace``, atomic on POSIX and Windows): a crash mid-write never leaves a truncated file
    under the final name. The final name follows SB3's rules (``.suffix`` added when there is none).
    """
    if not isinstance(path, (str, pathlib.Path)):
        write(path)
        return
    final = pathlib.Path(path)
    if final.suffix == "":
        final = pathlib.Path(f"{final}.{suffix}")
    if final.is_dir():
        warnings.warn(f"Path '{final}' is a folder. Will save instead to {final}_2", stacklevel=3)
        final = pathlib.Path(f"{final}_2")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _guess_algorithm(data: dict[str, Any]) -> str:
    """A readable guess of which SB3 algorithm saved a zip, from the module of its serialised policy class."""
    policy = data.get("policy_class")
    module = str(policy.get("__module__", "")) if isinstance(policy, dict) else ""
    names = {"sac": "SAC", "td3": "TD3", "ddpg": "DDPG", "ppo": "PPO", "a2c": "A2C", "dqn": "DQN"}
    for part in module.split("."):
        if part in names:
            return names[part]
    return f"{module.split('.')[0]} ({module})" if module else "non-POMP"


def check_model_zip(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Refuse, with a message naming the file, a corrupted zip or one that another algorithm saved."""
    if not isinstance(path, (str, pathlib.Path)):
        return
    file = pathlib.Path(path)
    if not file.is_file() and file.suffix == "" and pathlib.Path(f"{file}.zip").is_file():
        file = pathlib.Path(f"{file}.zip")
    if not file.is_file():
        return  # SB3 raises its FileNotFoundError
    try:
        with zipfile.ZipFile(file) as archive:
            names = archive.namelist()
            corrupted = archive.testzip()  # reads every member and checks its CRC
            raw = archive.read("data") if "data" in names else None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as error:
        raise ValueError(f"POMP.load: {file} is not a readable zip file (truncated or corrupted?): {error}") from error
    if corrupted is not None:
        raise ValueError(f"POMP.load: {file} is corrupted: member {corrupted!r} fails its CRC check.")
    if raw is None or "policy.pth" not in names:
        raise ValueError(f"POMP.load: {file} is not a Stable-Baselines3 model zip (it holds {names}).")
    try:
        data = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"POMP.load: {file} is corrupted: its 'data' member is not valid JSON.") from error
    if not isinstance(data, dict) or "model_train_freq" not in data or "n_ensemble" not in data:
        algo = _guess_algorithm(data) if isinstance(data, dict) else "another algorithm"
        raise ValueError(
            f"POMP.load: {file} was not saved by POMP (it looks like a {algo} model): load it with the class "
            "that saved it."
        )


def transition_faults(
    obs: Any,
    action: np.ndarray,
    reward: np.ndarray,
    new_obs: Any,
    dones: np.ndarray,
    infos: list[dict[str, Any]],
    max_abs: float | None,
) -> tuple[np.ndarray, str]:
    """
    Which of the envs' transitions of one step are valid (:func:`sb3_pomp.buffers.valid_rows`), and where the
    invalid values were, for the warning POMP gives when it stores them.

    :param obs: The observations the actions were taken in, ``[n_envs, ...]``.
    :param action: The stored actions.
    :param reward: The rewards.
    :param new_obs: The next observations (the reset observation where an episode ended: the real next
        observation is then the ``terminal_observation`` of its info, which is what SB3 stores).
    :param dones: Episode ends, ``[n_envs]``.
    :param infos: The envs' infos.
    :param max_abs: Largest absolute value a valid transition may hold (``None``: only NaN/inf are invalid).
    :return: ``(valid [n_envs] bool, names of the parts holding invalid values, comma-separated)``.
    """
    n_envs = len(dones)

    def ok(x: Any) -> np.ndarray:
        return valid_rows([np.asarray(x, dtype=np.float64).reshape(n_envs, -1)], max_abs)

    ok_next = ok(new_obs)
    for i, done in enumerate(dones):
        terminal = infos[i].get("terminal_observation") if done else None
        if terminal is not None:
            ok_next[i] = ok(np.broadcast_to(np.asarray(terminal), (n_envs, *np.shape(terminal))))[0]
    parts = {"reward": ok(reward), "observation": ok(obs), "next observation": ok_next, "action": ok(action)}
    valid = np.logical_and.reduce(list(parts.values()))
    return valid, ", ".join(name for name, good in parts.items() if not good.all())
