"""``compile_updates=True`` (compiled losses) and ``"update"`` (one compiled graph per whole update): equal to eager
mode, in a step and in training."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch._dynamo.utils
from settings import agent_state, assert_close_states, critic_batches, update_fn, updates_from_one_state

from sb3_pomp import POMP
from sb3_pomp.pomp.compilation import CompiledLoss, CompiledUpdate
from sb3_pomp.pomp.losses import maac_actor_loss, sac_critic_loss
from sb3_pomp.termination import never_terminates


def _tiny_run(tiny_pomp_config, compile_updates: bool | str, **kwargs) -> POMP:
    """The seeded tiny Hopper run of this module (80 updates, a model fit at step 101)."""
    model = POMP("MlpPolicy", "Hopper-v5", seed=4, compile_updates=compile_updates, **tiny_pomp_config(), **kwargs)
    model.learn(140)
    return model


@pytest.fixture(scope="module")
def no_termination_runs(tiny_pomp_config) -> tuple[POMP, POMP]:
    """
    The tiny run eager and with compile_updates="update", both without terminations. Over 80 updates a
    model-predicted state that lies on Hopper's healthy-range boundary within float rounding terminates in one
    run and not in the other (seen with this seed after issue 31's refit rule: 1.6e-4 apart in an Adam moment,
    4.8e-7 without terminations), a discrete event, not rounding; one update with Hopper's rule is compared in
    test_whole_update_is_one_graph_and_equals_the_eager_update.
    """
    return tuple(_tiny_run(tiny_pomp_config, mode, termination_fn=never_terminates) for mode in (False, "update"))


@pytest.fixture(scope="module")
def eager_run(tiny_pomp_config) -> POMP:
    return _tiny_run(tiny_pomp_config, False)


@pytest.fixture(scope="module")
def compiled_and_eager(tiny_pomp_config, eager_run) -> tuple[POMP, POMP]:
    """The same seeded tiny Hopper run, trained with compiled and with eager update losses."""
    return _tiny_run(tiny_pomp_config, True), eager_run


def _graph_counts() -> tuple[int, int]:
    """Graphs Dynamo compiled and graph breaks it met so far in this process."""
    counters = torch._dynamo.utils.counters
    return counters["stats"]["unique_graphs"], sum(counters["graph_break"].values())


@pytest.fixture(scope="module")
def whole_update_run(tiny_pomp_config) -> tuple[POMP, int, int]:
    """The same run with compile_updates="update", and the graphs and graph breaks its compilation added."""
    graphs, breaks = _graph_counts()
    model = _tiny_run(tiny_pomp_config, "update")
    new_graphs, new_breaks = _graph_counts()
    return model, new_graphs - graphs, new_breaks - breaks


@pytest.fixture(scope="module")
def reloaded_whole_update(whole_update_run, tmp_path_factory) -> POMP:
    """The compile_updates="update" agent saved and loaded with its replay buffer (a copy that tests may train)."""
    model, _, _ = whole_update_run
    folder = tmp_path_factory.mktemp("whole_update")
    model.save(folder / "agent.zip")
    model.save_replay_buffer(folder / "buffer.pkl")
    loaded = POMP.load(folder / "agent.zip", env=gym.make("Hopper-v5"))
    loaded.load_replay_buffer(folder / "buffer.pkl")
    return loaded


def test_compiled_losses_equal_eager_values_and_gradients(compiled_and_eager):
    model, _ = compiled_and_eager
    assert isinstance(model.learner.objectives.actor_loss, CompiledLoss) and isinstance(
        model.learner.objectives.critic_loss, CompiledLoss
    )
    starts = model._real_view().sample(model.batch_size).observations
    batch = critic_batches(model, 1)[0]
    args = (model.actor, model.critic, model.dynamics, model.termination_fn, model.horizon, model.gamma)
    results = []
    with model.dynamics.frozen_elites():
        for actor_loss, critic_loss in (
            (model.learner.objectives.actor_loss, model.learner.objectives.critic_loss),
            (maac_actor_loss, sac_critic_loss),
        ):
            th.manual_seed(11)  # compiled losses draw the eager random streams
            loss, log_prob = actor_loss(starts, *args, model.learner.temperature.value())
            actor_grads = th.autograd.grad(loss, list(model.actor.parameters()))
            q_loss = critic_loss(
                batch, model.actor, model.critic, model.critic_target, model.learner.temperature.value(), model.gamma
            )
            critic_grads = th.autograd.grad(q_loss, list(model.critic.parameters()))
            results.append((loss, log_prob, q_loss, *actor_grads, *critic_grads))
    for compiled, eager in zip(*results):
        th.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-5)
    assert results[0][0].item() != 0.0 and any(g.abs().sum() > 0 for g in results[0][3:])


def test_compiled_training_equals_eager_training_and_survives_save_load(compiled_and_eager, tmp_path):
    compiled, eager = compiled_and_eager
    assert compiled._n_updates == eager._n_updates > 0
    for a, b in zip(compiled.policy.parameters(), eager.policy.parameters()):
        th.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)
    th.testing.assert_close(compiled.log_ent_coef, eager.log_ent_coef, rtol=1e-4, atol=1e-5)

    compiled.save(tmp_path / "compiled.zip")
    loaded = POMP.load(tmp_path / "compiled.zip", env=gym.make("Hopper-v5"))
    assert loaded.compile_updates is True and isinstance(loaded.learner.objectives.actor_loss, CompiledLoss)
    obs = np.stack([compiled.observation_space.sample() for _ in range(4)])
    th.manual_seed(0)
    expected, _ = compiled.predict(obs, deterministic=True)
    th.manual_seed(0)
    actual, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(actual, expected, atol=1e-6)
    loaded.learn(5, reset_num_timesteps=False)  # keeps training with the (re)compiled losses
    assert loaded._n_updates > compiled._n_updates


def _unique_loss(x: th.Tensor) -> th.Tensor:
    return (x.sin() * 3.0 + x.cos().square()).sum()


def test_compiler_failure_raises_an_actionable_error():
    """A broken C++ toolchain must give an error naming the fix, never a silent eager fallback."""
    import torch._inductor.config as inductor_config

    loss = CompiledLoss(_unique_loss, "test loss")
    with inductor_config.patch({"cpp.cxx": ("/nonexistent/c++",), "force_disable_caches": True}):
        with pytest.raises(RuntimeError, match=r"C\+\+ compiler.*compile_updates=False"):
            loss(th.randn(16, 8))


# ------------------------------------------------------------------------------------ compile_updates="update"
def test_whole_update_is_one_graph_and_equals_the_eager_update(whole_update_run):
    """One compiled update and one eager update (backward, fused Adam) from the same state and seed: same losses,
    weights, target, temperature and optimiser moments (the moments carry the gradients)."""
    model, n_graphs, n_breaks = whole_update_run
    assert isinstance(model.learner.compiled_update, CompiledUpdate)
    assert n_graphs <= 1 and n_breaks == 0  # one graph for the whole update (none if compiled earlier here)
    batch = critic_batches(model, 1)[0]
    starts = model._real_view().sample(model.batch_size).observations
    with model.dynamics.frozen_elites():
        (losses, state), (eager_losses, eager_state) = updates_from_one_state(
            model,
            [
                lambda: update_fn(model)(0, batch, starts),
                lambda: update_fn(model, eager=True)(0, batch, starts),
            ],
        )
    for value, eager_value in zip(losses, eager_losses):
        th.testing.assert_close(value, eager_value, rtol=1e-5, atol=1e-6)
    assert_close_states(state, eager_state, rtol=1e-4, atol=1e-7)
    assert losses.actor_loss.item() != 0.0 and not th.equal(state["policy.actor.mu.weight"], model.actor.mu.weight)


def test_whole_update_training_equals_eager_training(no_termination_runs):
    """80 updates and a model fit: every weight, target weight, temperature and optimiser moment as in eager mode."""
    eager, model = no_termination_runs
    assert isinstance(model.learner.compiled_update, CompiledUpdate) and eager.learner.compiled_update is None
    assert model._n_updates == eager._n_updates > 0
    assert_close_states(agent_state(model), agent_state(eager), rtol=1e-4, atol=1e-6)


def test_whole_update_survives_save_load(whole_update_run, reloaded_whole_update):
    model, loaded = whole_update_run[0], reloaded_whole_update
    assert loaded.compile_updates == "update" and isinstance(loaded.learner.compiled_update, CompiledUpdate)
    assert_close_states(agent_state(loaded), agent_state(model), rtol=0.0, atol=0.0)
    n_updates = loaded._n_updates
    loaded.learn(5, reset_num_timesteps=False)  # keeps training with the compiled update
    assert loaded._n_updates == n_updates + 5 * loaded.n_policy_updates


def test_whole_update_undoes_a_faulty_train_call(reloaded_whole_update):
    """A critic whose output layer overflows float32: the call's compiled updates are undone (the optimiser states
    are replaced by the snapshot's), and the next call trains on from the restored state."""
    model = reloaded_whole_update
    corrupted = model.critic.layers[-1].weight
    good = corrupted.detach().clone()
    with th.no_grad():
        corrupted.mul_(1e25)
    before, skipped = agent_state(model), model.learner.n_skipped_calls
    try:
        with pytest.warns(RuntimeWarning, match=r"non-finite values \(NaN/inf\) in the critic/actor updates"):
            model.train(gradient_steps=1)
        assert_close_states(agent_state(model), before, rtol=0.0, atol=0.0)
        assert model.learner.n_skipped_calls == skipped + 1
    finally:
        with th.no_grad():
            corrupted.copy_(good)
    model.train(gradient_steps=1)
    assert all(math.isfinite(v) for v in model.actor.mu.weight.flatten().tolist())
    assert not th.equal(model.actor.mu.weight, before["policy.actor.mu.weight"])


def _unique_update(x: th.Tensor) -> th.Tensor:
    w = x.detach().requires_grad_(True)
    (grad,) = th.autograd.grad((w.tan() * 2.0 + w.sin().square()).sum(), [w])
    return grad


def test_whole_update_compiler_failure_raises_an_actionable_error():
    import torch._inductor.config as inductor_config

    update = CompiledUpdate(_unique_update, "test update")
    with inductor_config.patch({"cpp.cxx": ("/nonexistent/c++",), "force_disable_caches": True}):
        with pytest.raises(RuntimeError, match=r"C\+\+ compiler.*compile_updates=True.*compile_updates=False"):
            update(th.randn(16, 8))
