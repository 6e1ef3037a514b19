"""MBPO's model data (issue 31): refits keep their training on new data, and the model buffer keeps the last
``model_buffer_retain`` refits' rollouts, first in first out."""

from __future__ import annotations

import pytest
import torch as th
from settings import TINY_POMP_KWARGS

from sb3_pomp import POMP
from sb3_pomp.buffers import ModelReplayBuffer, TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_trainer import EnsembleTrainer

ENV = "InvertedPendulum-v5"


def _toy_data(n: int, seed: int):
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, 3, generator=g)
    act = th.rand(n, 1, generator=g) * 2 - 1
    next_obs = obs + th.stack([th.sin(obs[:, 0]) * act[:, 0], 0.3 * obs[:, 1] ** 2, th.tanh(obs[:, 2])], 1)
    next_obs = next_obs + 0.05 * th.randn(next_obs.shape, generator=g)
    return obs, act, obs[:, 0] * act[:, 0], next_obs


def _per_member(model: ProbabilisticEnsemble) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in model.named_parameters() if v.shape[0] == model.n_members}


# ------------------------------------------------------------------------------------------------ refits
def test_a_refit_on_new_data_keeps_its_first_epoch_and_never_returns_to_the_old_weights():
    """MBPO (bnn.py): every member's best starts at 1e10 at each fit, so the first epoch on the new data is kept
    even when no later epoch improves on it (here a threshold no gain can pass), and the fit stops after more
    than ``max_epochs_since_update`` epochs without progress."""
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=4, n_elites=2, hidden_sizes=(32, 32))
    EnsembleTrainer(model).fit(*_toy_data(1500, seed=0))
    before = _per_member(model)
    twin = ProbabilisticEnsemble(3, 1, n_members=4, n_elites=2, hidden_sizes=(32, 32))
    twin.load_state_dict(model.state_dict())

    new_data = _toy_data(3000, seed=1)
    info = EnsembleTrainer(model, improvement_threshold=10.0).fit(*new_data, generator=th.Generator().manual_seed(3))
    one_epoch = EnsembleTrainer(twin, max_epochs=1).fit(*new_data, generator=th.Generator().manual_seed(3))

    assert info.improved and info.epochs == 1 + 5 + 1 and one_epoch.epochs == 1
    after = _per_member(model)
    for name, weights in before.items():
        changed = (after[name] - weights).flatten(1).abs().amax(dim=1) > 0
        assert changed.all(), f"{name}: members {(~changed).nonzero().flatten().tolist()} kept pre-refit weights"
        assert th.equal(after[name], _per_member(twin)[name]), name  # exactly the first epoch's weights


def test_mbpo_refits_snapshot_on_holdout_mse():
    """The snapshot test compares holdout MSE (MBPO's ``mse_loss``), and the elites are the lowest-MSE members."""
    th.manual_seed(1)
    model = ProbabilisticEnsemble(3, 1, n_members=3, n_elites=2, hidden_sizes=(16,))
    seen: list[float] = []
    info = EnsembleTrainer(model, max_epochs=4).fit(*_toy_data(800, seed=2), epoch_callback=lambda e, m: seen.append(m))
    assert len(seen) == info.epochs == 4
    mse = th.tensor(info.holdout_mse_per_member)
    assert sorted(info.elites) == sorted(th.argsort(mse)[:2].tolist())


# ------------------------------------------------------------------------------------------------ model buffer
def _marked(n: int, mark: float) -> TransitionBatch:
    """``n`` transitions whose reward is ``mark`` (to tell the refits apart)."""
    return TransitionBatch(th.zeros(n, 2), th.zeros(n, 1), th.full((n,), mark), th.zeros(n, 2), th.zeros(n))


def _marks(buffer: ModelReplayBuffer) -> list[float]:
    state = buffer.state_dict()
    return [] if state["transitions"] is None else state["transitions"]["rewards"].tolist()


@pytest.mark.parametrize("sizes", [(5, 5, 5, 5, 5), (3, 7, 2, 6, 4, 1)])
def test_model_buffer_keeps_the_last_retain_refits_oldest_out_first(sizes):
    buffer = ModelReplayBuffer(capacity=3 * 7, obs_dim=2, action_dim=1, retain=3)
    for k, n in enumerate(sizes, start=1):
        buffer.begin_refit()
        buffer.add(_marked(n - 1, float(k)))  # a refit's rollouts arrive in several adds (one per horizon step)
        buffer.add(_marked(1, float(k)))
        kept = range(max(1, k - 2), k + 1)
        assert buffer.n_blocks == min(k, 3)
        assert _marks(buffer) == [float(j) for j in kept for _ in range(sizes[j - 1])]
        drawn = buffer.sample(4000).rewards
        assert set(drawn.tolist()) == {float(j) for j in kept}  # only the retained refits are sampled
        for j in kept:  # uniformly over transitions
            share = float((drawn == j).float().mean())
            assert abs(share - sizes[j - 1] / buffer.size()) < 0.05


def test_model_buffer_without_retain_keeps_the_last_capacity_transitions():
    buffer = ModelReplayBuffer(capacity=10, obs_dim=2, action_dim=1)
    for k in range(1, 5):
        buffer.begin_refit()
        buffer.add(_marked(4, float(k)))
    assert buffer.size() == 10 and _marks(buffer) == [2.0, 2.0] + [3.0] * 4 + [4.0] * 4


def _three_refits() -> ModelReplayBuffer:
    """A ring of 12 keeping 2 refits, after refits of 5, 6 and 4 transitions marked 1, 2, 3."""
    buffer = ModelReplayBuffer(capacity=12, obs_dim=2, action_dim=1, retain=2)
    for k, n in enumerate((5, 6, 4), start=1):
        buffer.begin_refit()
        buffer.add(_marked(n, float(k)))
    return buffer


def test_model_buffer_state_round_trip_and_mismatch():
    buffer = _three_refits()
    copy = ModelReplayBuffer(capacity=12, obs_dim=2, action_dim=1, retain=2)
    copy.load_state_dict(buffer.state_dict())
    assert copy.blocks == buffer.blocks == [6, 4] and _marks(copy) == _marks(buffer)
    th.manual_seed(0)
    a = buffer.sample(50)
    th.manual_seed(0)
    b = copy.sample(50)
    assert all(th.equal(x, y) for x, y in zip(a, b))
    copy.begin_refit()
    copy.add(_marked(3, 9.0))
    assert _marks(copy) == [3.0] * 4 + [9.0] * 3  # it goes on first in first out
    with pytest.raises(
        ValueError, match=r"capacity 12 and retain 2 \(10 transitions held\), but the buffer has 12 and 3"
    ):
        ModelReplayBuffer(capacity=12, obs_dim=2, action_dim=1, retain=3).load_state_dict(buffer.state_dict())
    with pytest.raises(ValueError, match=r"\(10 transitions held\), but the buffer has 8 and 2"):
        ModelReplayBuffer(capacity=8, obs_dim=2, action_dim=1, retain=2).load_state_dict(buffer.state_dict())


def test_model_buffer_state_loads_into_a_larger_ring_and_goes_on_first_in_first_out():
    """A run continued under a longer rollout schedule sizes its ring larger than its checkpoint's."""
    buffer = _three_refits()
    larger = ModelReplayBuffer(capacity=30, obs_dim=2, action_dim=1, retain=2)
    larger.load_state_dict(buffer.state_dict())
    assert larger.capacity == 30 and larger.blocks == [6, 4] and _marks(larger) == _marks(buffer)
    larger.begin_refit()
    larger.add(_marked(9, 9.0))  # more than the old ring had room for: the oldest refit goes as retain says
    assert larger.blocks == [4, 9] and _marks(larger) == [3.0] * 4 + [9.0] * 9


def test_pomp_model_buffer_holds_the_last_retain_refits():
    """Through POMP's schedule: after k refits the buffer holds min(k, retain) refits' rollouts, the oldest going
    first (rollout length 1: each refit adds ``rollout_batch_size`` transitions)."""
    model = POMP("MlpPolicy", ENV, seed=0, planner=None, model_buffer_retain=2, **TINY_POMP_KWARGS)
    n = model.rollout_batch_size
    model.learn(100)
    blocks = []
    for _ in range(4):  # one refit in each chunk: at steps 101, 151, 201 and 251
        model.learn(50, reset_num_timesteps=False)
        state = model.model_buffer.state_dict()
        blocks.append((state["blocks"], state["transitions"]["observations"]))
    assert model.model_pipeline.n_fits == 4 and model.model_buffer.capacity == 2 * n
    assert [b for b, _ in blocks] == [[n], [n, n], [n, n], [n, n]]
    for (_, older), (_, newer) in zip(blocks, blocks[1:]):
        assert th.equal(newer[:n], older[-n:])  # the previous refit's rollouts stay, now the oldest block
        assert not th.equal(newer[n:], older[-n:])  # beside a new refit's


def test_an_explicit_model_buffer_size_bounds_transitions_only():
    model = POMP("MlpPolicy", ENV, seed=0, planner=None, model_buffer_size=300, **TINY_POMP_KWARGS)
    model.learn(250)  # refits at 101, 151, 201
    assert model.model_buffer.retain is None and model.model_buffer.size() == 300
