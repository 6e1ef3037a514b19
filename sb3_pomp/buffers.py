"""Replay storage for model-generated transitions (POMP's ``D_model``) and fast views of SB3's real buffer."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer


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
    FIFO ring buffer of model-generated transitions, stored as torch tensors on ``device``.

    Storage is allocated on the first :meth:`add`, so loading an agent for inference never allocates it.
    It is not saved by ``save``/``save_replay_buffer``: a loaded or resumed agent regenerates it from the
    restored dynamics model at its next training step (see ``docs/design.md``).

    :param capacity: Maximum number of transitions kept.
    :param obs_dim: Observation size.
    :param action_dim: Action size.
    :param device: Where the tensors live.
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, device: th.device | str = "cpu") -> None:
        if capacity <= 0:
            raise ValueError(f"Model buffer capacity must be positive, got {capacity}.")
        self.capacity = int(capacity)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.device = th.device(device)
        self.pos = 0
        self.full = False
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
        return self.capacity if self.full else self.pos

    def reset(self) -> None:
        """Forget every transition (storage is kept)."""
        self.pos, self.full = 0, False

    def add(self, batch: TransitionBatch) -> None:
        """Append a batch of transitions, overwriting the oldest ones when full."""
        if self._storage is None:
            self._storage = self._allocate()
        n = batch.observations.shape[0]
        if n == 0:
            return
        if n >= self.capacity:
            batch = TransitionBatch(*(t[-self.capacity :] for t in batch))
            n = self.capacity
        idx = (th.arange(n, device=self.device) + self.pos) % self.capacity
        for store, values in zip(self._storage, batch):
            store[idx] = values.to(self.device, store.dtype)
        if self.pos + n >= self.capacity:
            self.full = True
        self.pos = (self.pos + n) % self.capacity

    def sample(self, n: int) -> TransitionBatch:
        """Uniformly sample ``n`` transitions with replacement (torch's global RNG, so seeding reproduces it)."""
        if self._storage is None or self.size() == 0:
            raise RuntimeError("The model buffer is empty: generate model rollouts before sampling from it.")
        idx = th.randint(0, self.size(), (n,), device=self.device)
        return TransitionBatch(*(t[idx] for t in self._storage))


class RealBufferView:
    """
    Torch access to an SB3 :class:`ReplayBuffer` for the model-based parts of POMP.

    On CPU the numpy storage is shared with torch (no copy); indices are drawn with torch's global RNG.
    ``dones`` are true terminations only: time-limit truncations (``timeouts``) are not terminal.

    :param buffer: The SB3 replay buffer (``optimize_memory_usage=False``).
    :param device: Device of the returned tensors.
    """

    def __init__(self, buffer: ReplayBuffer, device: th.device | str) -> None:
        if buffer.optimize_memory_usage:
            raise ValueError("POMP needs `optimize_memory_usage=False` (it reads next_observations directly).")
        self.buffer = buffer
        self.device = th.device(device)

    def size(self) -> int:
        """Number of stored transitions (all envs)."""
        return self.buffer.size() * self.buffer.n_envs

    def _flat(self, array: np.ndarray) -> np.ndarray:
        return array.reshape(array.shape[0] * array.shape[1], *array.shape[2:])

    def _get(self, idx: th.Tensor) -> TransitionBatch:
        b = self.buffer
        # Indices are over the flattened [buffer_size * n_envs] layout; only the first size() rows are valid
        # because rows are filled in time order for all envs at once.
        np_idx = idx.cpu().numpy()
        obs = self._flat(b.observations)[np_idx]
        next_obs = self._flat(b.next_observations)[np_idx]
        actions = self._flat(b.actions)[np_idx]
        rewards = self._flat(b.rewards)[np_idx]
        dones = self._flat(b.dones)[np_idx]
        if b.handle_timeout_termination:
            dones = dones * (1.0 - self._flat(b.timeouts)[np_idx])

        def to(x: np.ndarray) -> th.Tensor:
            return th.as_tensor(x, dtype=th.float32).to(self.device)

        return TransitionBatch(to(obs), to(actions), to(rewards), to(next_obs), to(dones))

    def sample(self, n: int) -> TransitionBatch:
        """Uniformly sample ``n`` transitions with replacement."""
        return self._get(th.randint(0, self.size(), (n,)))

    def all(self) -> TransitionBatch:
        """Every stored transition (used to fit the dynamics model)."""
        return self._get(th.arange(self.size()))
