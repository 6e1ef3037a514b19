"""
Saving and loading a POMP agent: SB3's ``save``/``load`` and replay-buffer files, written atomically, with clear
errors for bad files, the RNG states for an exact resume, and float-only ``get_parameters`` (docs/reliability.md).
"""

from __future__ import annotations

import io
import pathlib
import pickle
import zipfile
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv

from sb3_pomp.pomp.safety import atomic_write, capture_rng_state, check_model_zip, restore_rng_state

SelfAlgorithm = TypeVar("SelfAlgorithm", bound="POMPPersistence")


class POMPPersistence(OffPolicyAlgorithm):
    """
    The persistence half of :class:`sb3_pomp.POMP` (a base class of it, never used alone).

    * ``save`` writes atomically (a temporary file, then ``os.replace``) and adds the process-wide RNG states;
      ``load`` gives a ``ValueError`` naming the file for a truncated, corrupted or foreign zip, and restores
      the RNG states at the next ``learn()``.
    * ``get_parameters`` holds floating-point tensors only; the integer state (the ensemble's elites, batch-norm
      counters) travels in the zip's data.
    * ``save_replay_buffer``/``load_replay_buffer``: atomic, and checked against the agent's spaces.
    * ``save_model_buffer``/``load_model_buffer``: the model rollouts, for an exact resume between refits.
    """

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "dynamics",
            "model_buffer",
            "_pending_rng_state",
            "_critic_loss",
            "_actor_loss",
            "_compiled_update",
            "batch_norm_stats",
            "batch_norm_stats_target",
            # A learned termination rule is the policy's module (saved in policy.pth): rebuilt by _setup_model.
            *(["termination_fn"] if self.__dict__.get("_learned_termination") else []),
        ]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """
        SB3's ``save``, written atomically (temporary file, then ``os.replace``) and with the process-wide RNG
        states (torch, numpy, python, action space) so that a resumed run continues the same random streams.
        """
        # A loaded agent that has not trained yet keeps the streams of the run it was loaded from.
        pending = self.__dict__.get("_pending_rng_state")
        self._saved_rng_state = pending if pending is not None else capture_rng_state(self.action_space)
        # Integer state leaves get_parameters() (float tensors only) and travels in the zip's data instead.
        self._policy_integer_state = self._integer_state()
        self._refresh_vec_normalize_stats(training=False)
        try:
            atomic_write(
                path, "zip", lambda file: super(POMPPersistence, self).save(file, exclude=exclude, include=include)
            )
        finally:
            self.__dict__.pop("_saved_rng_state", None)
            self.__dict__.pop("_policy_integer_state", None)

    def _integer_state(self) -> dict[str, Any]:
        """The policy's non-floating-point state (the ensemble's ``elites`` and ``n_fits``, batch-norm counters)."""
        return {name: t.tolist() for name, t in self.policy.state_dict().items() if not t.is_floating_point()}

    def get_parameters(self) -> dict[str, dict]:
        """
        SB3's ``get_parameters`` with floating-point tensors only in the policy's state dict, so that code that
        treats every entry as a parameter (``th.rand_like(p)``, averaging, ...) works. The integer state (the
        ensemble's ``elites`` and ``n_fits``, batch-norm ``num_batches_tracked``) is saved in the zip's data by
        :meth:`save` and restored by :meth:`load`; ``model.policy.state_dict()`` still holds everything.
        """
        params = super().get_parameters()
        params["policy"] = type(params["policy"])(
            (name, t) for name, t in params["policy"].items() if t.is_floating_point()
        )
        return params

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        SB3's ``set_parameters``, for the float-only state dicts of :meth:`get_parameters` as well as for full ones
        (zips saved before the integer state moved to the data still load). Integer entries missing from the
        policy's state dict come from the zip's data when loading a zip, else keep their current values.

        :param load_path_or_dict: A zip saved by :meth:`save`, or a dict as returned by :meth:`get_parameters`.
        :param exact_match: As in SB3: every float parameter of every module must be given.
        :param device: Device to load the tensors on.
        """
        integer_state = self.__dict__.pop("_policy_integer_state", None)  # set by load() from the zip's data
        if isinstance(load_path_or_dict, dict):
            params = dict(load_path_or_dict)
        else:
            data, params, _ = load_from_zip_file(load_path_or_dict, device=device)
            integer_state = (data or {}).get("_policy_integer_state")
        if "policy.dynamics.optimizer" in params:  # zips saved before the trainer left the ensemble (issue 14)
            params["policy.dynamics_trainer.optimizer"] = params.pop("policy.dynamics.optimizer")
        if isinstance(params.get("policy"), dict):
            params["policy"] = self._with_integer_state(params["policy"], integer_state)
        super().set_parameters(params, exact_match=exact_match, device=device)

    def _with_integer_state(self, state: dict[str, th.Tensor], integer_state: dict[str, Any] | None) -> dict:
        """``state`` completed with the policy's integer entries it lacks (from ``integer_state``, else current)."""
        full = type(state)(state)
        for name, current in self.policy.state_dict().items():
            if current.is_floating_point() or name in full:
                continue
            if integer_state is not None and name in integer_state:
                value = th.as_tensor(integer_state[name], dtype=current.dtype)
                if value.shape != current.shape:
                    raise ValueError(
                        f"POMP.set_parameters: the saved {name} has shape {tuple(value.shape)}, this agent's "
                        f"{tuple(current.shape)}: the zip was saved by an agent with other settings "
                        "(e.g. n_elites); load it with POMP.load instead."
                    )
                full[name] = value
            else:
                full[name] = current.clone()
        return full

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """SB3's ``save_replay_buffer``, written atomically (the model buffer is not saved: see docs/reliability.md)."""
        assert self.replay_buffer is not None, "The replay buffer is not defined"
        atomic_write(path, "pkl", lambda file: save_to_pkl(file, self.replay_buffer, self.verbose))

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        SB3's ``load_replay_buffer`` with clear errors: a truncated or corrupted file, or a buffer whose spaces
        do not match this agent, raises a ``ValueError`` naming the file and leaves the current buffer in place.
        """
        try:
            buffer = load_from_pkl(path, self.verbose)
        except FileNotFoundError:
            raise
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as e:
            raise ValueError(f"POMP.load_replay_buffer: could not read {path} (truncated or corrupted?): {e!r}") from e
        if not isinstance(buffer, ReplayBuffer):
            kind = type(buffer).__name__
            raise ValueError(f"POMP.load_replay_buffer: {path} holds a {kind}, not an SB3 ReplayBuffer.")
        if tuple(buffer.obs_shape) != tuple(self.observation_space.shape) or buffer.action_dim != self._action_dim:
            raise ValueError(
                f"POMP.load_replay_buffer: {path} holds observations {tuple(buffer.obs_shape)} and actions of size "
                f"{buffer.action_dim}, this agent has {tuple(self.observation_space.shape)} and {self._action_dim}."
            )
        if not hasattr(buffer, "handle_timeout_termination"):  # pragma: no cover - SB3 < 2.1 buffers
            buffer.handle_timeout_termination = False
            buffer.timeouts = np.zeros_like(buffer.dones)
        buffer.device = self.device
        self.replay_buffer = buffer

    def save_model_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the model buffer (the retained refits' model rollouts, ``D_model``) atomically, so that a resumed
        run samples the same critic batches as an uninterrupted one (``load_model_buffer``). Optional: without it
        a loaded agent regenerates the buffer from its restored model at its next training step, holding one
        refit's rollouts until ``model_buffer_retain`` refits have refilled it (docs/reliability.md).
        """
        atomic_write(path, "pt", lambda file: th.save(self.model_buffer.state_dict(), file))

    def load_model_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Restore a model buffer written by ``save_model_buffer`` (a ``ValueError`` for one of other settings)."""
        try:
            state = th.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except (pickle.UnpicklingError, EOFError, RuntimeError, ValueError) as e:
            raise ValueError(f"POMP.load_model_buffer: could not read {path} (truncated or corrupted?): {e!r}") from e
        self.model_buffer.load_state_dict(state)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        resume_rng: bool | None = None,
        **kwargs: Any,
    ) -> SelfAlgorithm:
        """
        SB3's ``load`` with clear errors (a ``ValueError`` naming the file for a truncated or corrupted zip
        and for a zip saved by another algorithm) and an exact resume of the random streams.

        :param resume_rng: Restore the torch/numpy/python/action-space RNG states saved in the zip at the
            next ``learn()`` (so that ``learn(N); save; load; learn(M)`` draws what ``learn(N + M)`` draws).
            ``None`` (default): restore unless a ``seed`` is passed, which then wins.
        :param kwargs: As in SB3 (attributes to change, e.g. ``learning_starts=0``).
        """
        check_model_zip(path)
        try:
            model = super().load(
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, KeyError) as error:
            raise ValueError(f"POMP.load: could not load {path}: {error}") from error
        rng_state = model.__dict__.pop("_saved_rng_state", None)
        if resume_rng is None:
            resume_rng = "seed" not in kwargs
        if resume_rng and isinstance(rng_state, dict):
            model._pending_rng_state = rng_state
        return model

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "policy.dynamics_trainer.optimizer"]
        if getattr(self.policy, "termination_trainer", None) is not None:
            state_dicts.append("policy.termination_trainer.optimizer")
        if self.ent_coef_optimizer is not None:
            state_dicts.append("ent_coef_optimizer")
            return state_dicts, ["log_ent_coef"]
        return state_dicts, ["ent_coef_tensor"]

    def _resume_rng_streams(self) -> None:
        """At the first ``learn()`` after ``load``: continue the random streams of the saved run."""
        pending_rng = self.__dict__.pop("_pending_rng_state", None)
        if pending_rng is not None:
            restore_rng_state(pending_rng, self.action_space)
