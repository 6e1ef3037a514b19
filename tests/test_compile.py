"""``compile_updates=True``: torch.compile'd update losses equal the eager ones, in a step and in training."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_pomp import POMP
from sb3_pomp.pomp.compilation import CompiledLoss
from sb3_pomp.pomp.losses import maac_actor_loss, sac_critic_loss


@pytest.fixture(scope="module")
def compiled_and_eager(tiny_pomp_config) -> tuple[POMP, POMP]:
    """The same seeded tiny Hopper run, trained with compiled and with eager update losses."""
    models = []
    for compile_updates in (True, False):
        model = POMP("MlpPolicy", "Hopper-v5", seed=4, compile_updates=compile_updates, **tiny_pomp_config())
        model.learn(140)
        models.append(model)
    return models[0], models[1]


def test_compiled_losses_equal_eager_values_and_gradients(compiled_and_eager):
    model, _ = compiled_and_eager
    assert isinstance(model._actor_loss, CompiledLoss) and isinstance(model._critic_loss, CompiledLoss)
    starts = model._real_view().sample(model.batch_size).observations
    batch = model._sample_critic_batches(1)[0]
    args = (model.actor, model.critic, model.dynamics, model.termination_fn, model.horizon, model.gamma)
    results = []
    with model.dynamics.frozen_elites():
        for actor_loss, critic_loss in ((model._actor_loss, model._critic_loss), (maac_actor_loss, sac_critic_loss)):
            th.manual_seed(11)  # compiled losses draw the eager random streams
            loss, log_prob = actor_loss(starts, *args, model._ent_coef())
            actor_grads = th.autograd.grad(loss, list(model.actor.parameters()))
            q_loss = critic_loss(batch, model.actor, model.critic, model.critic_target, model._ent_coef(), model.gamma)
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
    assert loaded.compile_updates is True and isinstance(loaded._actor_loss, CompiledLoss)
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
