"""Replay storage for model-generated transitions (POMP's ``D_model``) and fast views of SB3's real buffer."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

Array = TypeVar("Array", np.ndarray, th.Tensor)


def valid_rows(parts: Sequence[Array], max_abs: float | None = None) -> Array:
    """
    Which transitions are valid: every entry finite and, with ``max_abs``, at most ``max_abs`` in absolute value.

    The one definition of a valid transition, for numpy arrays (the real buffer, the env's transitions as they
    are stored) and torch tensors (model fits) alike.

    :param parts: Arrays or tensors with the transitions along their first axis (observations, actions,
        rewards, next observations, in any order), all of the same kind.
    :param max_abs: Largest absolute value allowed (``None``: only NaN/inf are invalid).
    :return: Bool ``[N]`` of the same kind as ``parts``.
    """
    bound = math.inf if max_abs is None else float(max_abs)
    ok = None
    for part in parts:
        flat = part.reshape(part.shape[0], -1)
        # NaN compares False: also rejected. Without a bound, `< inf` rejects inf; with one, inf exceeds it.
        rows = ((abs(flat) < bound) if max_abs is None else (abs(flat) <= bound)).all(axis=1)
        ok = rows if ok is None else ok & rows
    assert ok is not None, "valid_rows needs at least one array"
    return ok


class TransitionBatch(NamedTuple):
    """A batch of transitions as torch tensors (``rewards`` and ``dones`` have shape ``[N]``)."""

    observations: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor

    @staticmethod
    def cat(a: TransitionBatch, b: TransitionBatch) -> TransitionBatch:
        return TransitionBatch(*(th.cat([x, y], dim=0) for x, y in zip(a, b)))

    def split(self, n_chunks: int) -> list[TransitionBatch]:
        """Split into ``n_chunks`` equal consecutive batches (the length must be divisible)."""
        parts = [t.chunk(n_chunks, dim=0) for t in self]
        return [TransitionBatch(*(p[i] for p in parts)) for i in range(n_chunks)]


class ModelReplayBuffer:
    """
    First-in first-out buffer of model-generated transitions (POMP's ``D_model``), stored as torch tensors on
    ``device`` in a ring of ``capacity`` transitions.

    With ``retain``, the buffer keeps the rollouts of the last ``retain`` refits, as MBPO's model pool keeps one
    epoch of rollouts (four refits at 250 steps): :meth:`begin_refit` opens a new refit's block and drops the oldest
    block once ``retain`` are held. Without it the buffer keeps the last ``capacity`` transitions. Either way a
    block larger than the ring loses its oldest transitions first.

    Storage is allocated on the first :meth:`add`, so loading an agent for inference never allocates it.
    It is not saved by ``save``/``save_replay_buffer``: a loaded agent regenerates it from the restored dynamics
    model at its next training step, unless :meth:`state_dict` was saved and is loaded back (an exact resume,
    see ``docs/reliability.md``).

    :param capacity: Maximum number of transitions kept.
    :param obs_dim: Observation size.
    :param action_dim: Action size.
    :param device: Where the tensors live.
    :param retain: How many refits' blocks are kept (``None``: only ``capacity`` bounds the buffer).
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        device: th.device | str = "cpu",
        retain: int | None = None,
    ) -> None:
        if capacity <= 0:
            raise ValueError(f"Model buffer capacity must be positive, got {capacity}.")
        if retain is not None and int(retain) < 1:
            raise ValueError(f"Model buffer retain must be >= 1 refit or None, got {retain}.")
        self.capacity = int(capacity)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.device = th.device(device)
        self.retain = None if retain is None else int(retain)
        self.pos = 0
        #: Transitions held per block, oldest first (the valid window ends at ``pos``).
        self.blocks: list[int] = []
        self._storage: TransitionBatch | None = None

    def _allocate(self) -> TransitionBatch:
        c, d = self.capacity, self.device
        return TransitionBatch(
            th.zeros(c, self.obs_dim, device=d),
            th.zeros(c, self.action_dim, device=d),
            th.zeros(c, device=d),
            th.zeros(c, self.obs_dim, device=d),
            th.zeros(c, device=d),
        )

    def size(self) -> int:
        """Number of transitions currently stored."""
        return sum(self.blocks)

    @property
    def n_blocks(self) -> int:
        """Number of refits' blocks held (``begin_refit`` calls since the oldest kept one)."""
        return len(self.blocks)

    def reset(self) -> None:
        """Forget every transition (storage is kept)."""
        self.pos, self.blocks = 0, []

    def begin_refit(self) -> None:
        """Open the block of a new refit's rollouts; with ``retain``, the oldest block goes once ``retain`` are held."""
        if self.retain is not None:
            del self.blocks[: max(0, len(self.blocks) - self.retain + 1)]
        self.blocks.append(0)

    def add(self, batch: TransitionBatch) -> None:
        """Append a batch of transitions to the newest block, overwriting the oldest ones when the ring is full."""
        if self._storage is None:
            self._storage = self._allocate()
        if not self.blocks:
            self.blocks.append(0)
        n = batch.observations.shape[0]
        if n == 0:
            return
        if n >= self.capacity:
            batch = TransitionBatch(*(t[-self.capacity :] for t in batch))
            n = self.capacity
        idx = (th.arange(n, device=self.device) + self.pos) % self.capacity
        for store, values in zip(self._storage, batch):
            store[idx] = values.to(self.device, store.dtype)
        self.pos = (self.pos + n) % self.capacity
        self.blocks[-1] += n
        excess = self.size() - self.capacity  # the ring overwrote the oldest transitions
        while excess > 0:
            dropped = min(excess, self.blocks[0])
            self.blocks[0] -= dropped
            excess -= dropped
            if self.blocks[0] == 0 and len(self.blocks) > 1:
                self.blocks.pop(0)

    def _window(self, offsets: th.Tensor) -> th.Tensor:
        """Ring indices of positions ``offsets`` (0 = oldest) in the valid window."""
        return (offsets + (self.pos - self.size())) % self.capacity

    def sample(self, n: int) -> TransitionBatch:
        """Uniformly sample ``n`` transitions with replacement (torch's global RNG, so seeding reproduces it)."""
        if self._storage is None or self.size() == 0:
            raise RuntimeError("The model buffer is empty: generate model rollouts before sampling from it.")
        idx = self._window(th.randint(0, self.size(), (n,), device=self.device))
        return TransitionBatch(*(t[idx] for t in self._storage))

    def state_dict(self) -> dict:
        """The held transitions (oldest first, on the CPU) and their blocks: what :meth:`load_state_dict` restores."""
        size = self.size()
        held = None
        if self._storage is not None and size:
            idx = self._window(th.arange(size, device=self.device))
            held = TransitionBatch(*(t[idx].cpu() for t in self._storage))._asdict()
        return {"capacity": self.capacity, "retain": self.retain, "blocks": list(self.blocks), "transitions": held}

    def load_state_dict(self, state: dict) -> None:
        """
        Restore :meth:`state_dict`'s contents. The retain must match this buffer's; the capacity may differ when
        the held transitions fit (e.g. a run continued under a rollout-length schedule that sizes the ring for
        longer rollouts): they are held as they were, oldest first, and the ring goes on from them.
        """
        held = sum(int(b) for b in state["blocks"])
        if state["retain"] != self.retain or held > self.capacity:
            raise ValueError(
                f"This model buffer state was saved with capacity {state['capacity']} and retain {state['retain']} "
                f"({held} transitions held), but the buffer has {self.capacity} and {self.retain}: build the agent "
                "with the same model_buffer_retain / model_buffer_size / rollout settings, or skip loading the model "
                "buffer (it is regenerated at the next training step)."
            )
        self.reset()
        if state["transitions"] is not None:
            self.add(TransitionBatch(**state["transitions"]))
        self.blocks = [int(b) for b in state["blocks"]]


class RealBufferView:
    """
    Torch access to an SB3 :class:`ReplayBuffer` for the model-based parts of POMP.

    On CPU the numpy storage is shared with torch (no copy); indices are drawn with torch's global RNG.
    ``dones`` are true terminations only: time-limit truncations (``timeouts``) are not terminal.

    Invalid transitions (a NaN/inf, or with ``max_abs`` a value larger than ``max_abs`` in absolute value, in
    the observation, action, reward or next observation, e.g. from a faulty env) stay in the SB3 buffer but
    are never returned: :meth:`sample` redraws them (so it samples uniformly among the valid transitions and
    draws exactly what it drew before when every transition is valid) and :meth:`all` leaves them out. The
    check runs on the host on the sampled rows only, so it costs no device synchronisation.

    :param buffer: The SB3 replay buffer (``optimize_memory_usage=False``).
    :param device: Device of the returned tensors.
    :param max_abs: Largest absolute value a valid transition may hold (``None``: only non-finite values are
        invalid).
    """

    #: Rejection rounds before :meth:`sample` falls back to listing every valid transition.
    max_redraws = 8

    def __init__(self, buffer: ReplayBuffer, device: th.device | str, max_abs: float | None = None) -> None:
        if buffer.optimize_memory_usage:
            raise ValueError("POMP needs `optimize_memory_usage=False` (it reads next_observations directly).")
        self.buffer = buffer
        self.device = th.device(device)
        self.max_abs = max_abs

    def size(self) -> int:
        """Number of stored transitions (all envs)."""
        return self.buffer.size() * self.buffer.n_envs

    def _flat(self, array: np.ndarray) -> np.ndarray:
        return array.reshape(array.shape[0] * array.shape[1], *array.shape[2:])

    def _gather(self, np_idx: np.ndarray) -> tuple[np.ndarray, ...]:
        # Indices are over the flattened [buffer_size * n_envs] layout; only the first size() rows are valid
        # because rows are filled in time order for all envs at once.
        b = self.buffer
        obs = self._flat(b.observations)[np_idx]
        next_obs = self._flat(b.next_observations)[np_idx]
        actions = self._flat(b.actions)[np_idx]
        rewards = self._flat(b.rewards)[np_idx]
        dones = self._flat(b.dones)[np_idx]
        if b.handle_timeout_termination:
            dones = dones * (1.0 - self._flat(b.timeouts)[np_idx])
        return obs, actions, rewards, next_obs, dones

    def _valid_rows(
        self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray
    ) -> np.ndarray:
        return valid_rows((obs, actions, rewards, next_obs), self.max_abs)

    def valid_mask(self) -> np.ndarray:
        """``[size()]`` bool: which stored transitions are valid (a full scan: for diagnostics and fallbacks)."""
        obs, actions, rewards, next_obs, _ = self._gather(np.arange(self.size()))
        return self._valid_rows(obs, actions, rewards, next_obs)

    def _to_batch(self, arrays: tuple[np.ndarray, ...]) -> TransitionBatch:
        def to(x: np.ndarray) -> th.Tensor:
            return th.as_tensor(x, dtype=th.float32).to(self.device)

        obs, actions, rewards, next_obs, dones = arrays
        return TransitionBatch(to(obs), to(actions), to(rewards), to(next_obs), to(dones))

    def _get(self, idx: th.Tensor) -> TransitionBatch:
        return self._to_batch(self._gather(idx.cpu().numpy()))

    def sample(self, n: int) -> TransitionBatch:
        """Uniformly sample ``n`` valid transitions with replacement."""
        size = self.size()
        np_idx = th.randint(0, size, (n,)).numpy()
        arrays = self._gather(np_idx)
        bad = ~self._valid_rows(*arrays[:4])
        if not bad.any():
            return self._to_batch(arrays)
        # Rejection sampling: redraw the invalid rows (exactly uniform over the valid transitions).
        for _ in range(self.max_redraws):
            n_bad = int(bad.sum())
            np_idx[bad] = th.randint(0, size, (n_bad,)).numpy()
            arrays = self._gather(np_idx)
            bad = ~self._valid_rows(*arrays[:4])
            if not bad.any():
                return self._to_batch(arrays)
        valid = np.flatnonzero(self.valid_mask())
        if valid.size == 0:
            raise RuntimeError(
                "Every transition in the real replay buffer is invalid (NaN/inf or huge values): check the env."
            )
        np_idx[bad] = valid[th.randint(0, valid.size, (int(bad.sum()),)).numpy()]
        return self._to_batch(self._gather(np_idx))

    def all(self) -> TransitionBatch:
        """Every valid stored transition (used to fit the dynamics model)."""
        arrays = self._gather(np.arange(self.size()))
        ok = self._valid_rows(*arrays[:4])
        if not ok.all():
            arrays = tuple(a[ok] for a in arrays)
        return self._to_batch(arrays)
