"""
CUDA checks (``pytest -m cuda``, skipped without a CUDA device; ``benchmarks/gpu_check.sh`` runs them): POMP's
training, the planners, the ensemble fit, ``PlannedAgent``, saving and the compiled paths on ``device="cuda"``,
each against the CPU or the eager result where one exists.

``SB3_POMP_CUDA_TEST_DEVICE=cpu pytest -m cuda tests/test_cuda.py`` runs the same checks with the CPU as the
second device (CPU against CPU): a check of the tests themselves on a machine without CUDA, not of CUDA.
"""

from __future__ import annotations

import dataclasses
import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import critic_batches, predict_members
from stable_baselines3 import SAC
from torch import nn

from sb3_pomp import POMP, PlannedAgent
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_trainer import EnsembleTrainer
from sb3_pomp.planning import (
    CEMPlanner,
    D3PPlanner,
    GradientPlanner,
    LQProblem,
    MPPIPlanner,
    PlanResult,
    RandomShootingPlanner,
    make_lq,
)
from sb3_pomp.pomp.losses import maac_actor_loss, sac_critic_loss

#: The device under test ("cuda" unless the variable says otherwise, see the module docstring).
DEVICE = os.environ.get("SB3_POMP_CUDA_TEST_DEVICE", "cuda")

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(DEVICE.startswith("cuda") and not th.cuda.is_available(), reason="no CUDA device"),
]

ENV = "Hopper-v5"


def on_device(tensor: th.Tensor) -> bool:
    return tensor.device.type == th.device(DEVICE).type


def assert_module_on_device(module: nn.Module, what: str) -> None:
    for name, tensor in [*module.named_parameters(), *module.named_buffers()]:
        assert on_device(tensor), f"{what}.{name} is on {tensor.device}, not {DEVICE}"


def assert_optimizer_on_device(optimizer: th.optim.Optimizer, what: str) -> None:
    states = [state for state in optimizer.state.values()]
    assert states, f"{what} has no state: it never stepped"
    for state in states:
        for key, value in state.items():
            # Non-fused, non-capturable Adam keeps its step count on the CPU by design.
            if isinstance(value, th.Tensor) and key != "step":
                assert on_device(value), f"{what} state {key!r} is on {value.device}"


def replay_obs(agent, n: int, device: str) -> th.Tensor:
    return th.as_tensor(agent.replay_buffer.observations[:n, 0], dtype=th.float32, device=device)


def plan_with(agent: POMP, obs: th.Tensor, planner=None) -> PlanResult:
    """The agent's deterministic decision-time plan (with its own planner, or ``planner`` on its problem)."""
    agent.policy.set_training_mode(False)
    decision = agent.policy.planner
    if planner is None:
        return decision.plan(agent.policy, obs, deterministic=True)
    with agent.dynamics.frozen_elites():
        return planner.plan(obs, decision.problem(agent.policy, deterministic=True), deterministic=True)


def assert_same_plans(actual: PlanResult, expected: PlanResult, atol: float) -> None:
    th.testing.assert_close(actual.actions.cpu(), expected.actions.cpu(), rtol=0, atol=atol)
    th.testing.assert_close(actual.objective.cpu(), expected.objective.cpu(), rtol=1e-4, atol=atol)


@pytest.fixture(scope="module")
def cuda_agent(tiny_pomp_config) -> POMP:
    """A tiny POMP run of 300 Hopper steps on the device (refits at steps 101, 151, ..., 251)."""
    agent = POMP("MlpPolicy", ENV, seed=0, device=DEVICE, **tiny_pomp_config())
    agent.learn(300)
    return agent


@pytest.fixture(scope="module")
def cpu_agent_file(tiny_pomp_config, tmp_path_factory) -> tuple[POMP, str]:
    """A tiny POMP run of 250 Hopper steps on the CPU, saved."""
    agent = POMP("MlpPolicy", ENV, seed=1, device="cpu", **tiny_pomp_config())
    agent.learn(250)
    path = str(tmp_path_factory.mktemp("cpu_agent") / "agent.zip")
    agent.save(path)
    return agent, path


# ------------------------------------------------------------------------------------------------ training
def test_pomp_trains_on_cuda_with_everything_on_the_device(cuda_agent: POMP) -> None:
    agent = cuda_agent
    assert agent.device.type == th.device(DEVICE).type
    assert agent._n_updates > 0 and agent.model_pipeline.n_fits >= 1 and agent.dynamics.is_fitted
    assert_module_on_device(agent.policy, "policy")  # actor, critic, target critic and the dynamics ensemble
    assert on_device(agent.log_ent_coef)
    assert_optimizer_on_device(agent.actor.optimizer, "actor optimizer")
    assert_optimizer_on_device(agent.critic.optimizer, "critic optimizer")
    assert_optimizer_on_device(agent.model_pipeline.trainer.optimizer, "ensemble optimizer")
    assert all(bool(th.isfinite(p).all()) for p in agent.policy.parameters())

    assert agent.model_buffer.size() > 0 and agent.model_buffer.device.type == th.device(DEVICE).type
    assert all(on_device(t) for t in agent.model_buffer._storage)
    for batch in (agent._real_view().sample(16), agent.model_buffer.sample(16), *critic_batches(agent, 2)):
        assert all(on_device(t) for t in batch), "a sampled batch left the device"

    obs = replay_obs(agent, 8, DEVICE)
    result = plan_with(agent, obs)
    assert on_device(result.actions) and on_device(result.objective)
    assert int(result.n_fallback) == 0
    actions, _ = agent.predict(obs.cpu().numpy(), deterministic=True)
    assert actions.shape == (8, 3) and np.isfinite(actions).all() and np.abs(actions).max() <= 1.0


def test_predict_of_a_cpu_trained_agent_on_cuda_equals_cpu(cpu_agent_file: tuple[POMP, str]) -> None:
    """The same weights give the same D3P decisions on both devices (POMP.load(..., device="cuda"))."""
    cpu_agent, path = cpu_agent_file
    gpu_agent = POMP.load(path, device=DEVICE)
    assert_module_on_device(gpu_agent.policy, "loaded policy")
    obs = replay_obs(cpu_agent, 16, "cpu")
    expected = plan_with(cpu_agent, obs)
    actual = plan_with(gpu_agent, obs.to(DEVICE))
    assert float(expected.diagnostics["improvement"].max()) > 0, "the planner did not move any plan"
    assert_same_plans(actual, expected, atol=1e-4)
    np.testing.assert_allclose(
        gpu_agent.predict(obs.numpy(), deterministic=True)[0],
        cpu_agent.predict(obs.numpy(), deterministic=True)[0],
        atol=1e-4,
    )


# ------------------------------------------------------------------------------------------------ planners
def lq_on(lq: LQProblem, device: str) -> LQProblem:
    """The same LQ problem with its tensors on ``device``."""
    tensors = {f.name: getattr(lq, f.name) for f in dataclasses.fields(lq)}
    return dataclasses.replace(lq, **{k: v.to(device) for k, v in tensors.items() if isinstance(v, th.Tensor)})


DETERMINISTIC_PLANNERS = {
    "d3p": lambda h: D3PPlanner(horizon=h),
    "d3p paper feedback": lambda h: D3PPlanner(
        horizon=h, n_iterations=4, n_step_sizes=8, feedback=True, value_gradient="paper"
    ),
    "d3p line": lambda h: D3PPlanner(horizon=h, search="line"),
    "d3p func": lambda h: D3PPlanner(horizon=h, backward="func"),
    "gradient adam": lambda h: GradientPlanner(horizon=h),
    "gradient sgd": lambda h: GradientPlanner(horizon=h, optimizer="sgd", lr=0.1),
}


@pytest.mark.parametrize("name", sorted(DETERMINISTIC_PLANNERS))
def test_deterministic_planners_on_cuda_equal_cpu_on_lq(name: str) -> None:
    lq = make_lq(3, n_obs=16)
    planner = DETERMINISTIC_PLANNERS[name](lq.horizon)
    expected = planner.plan(lq.obs, lq.problem())
    gpu = lq_on(lq, DEVICE)
    actual = planner.plan(gpu.obs, gpu.problem())
    assert on_device(actual.actions) and actual.actions.dtype == th.float64
    assert float(expected.diagnostics["improvement"].mean()) > 0, "the planner did not improve the plans"
    assert_same_plans(actual, expected, atol=1e-8)
    # Batched on the device equals one observation at a time.
    for i in (0, 7):
        single = planner.plan(gpu.obs[i : i + 1], gpu.problem())
        th.testing.assert_close(single.actions[0], actual.actions[i], rtol=0, atol=1e-8)


SAMPLING_PLANNERS = {
    "cem": lambda h: CEMPlanner(horizon=h),
    "mppi": lambda h: MPPIPlanner(horizon=h),
    "random shooting": lambda h: RandomShootingPlanner(horizon=h, n_samples=512),
}


def closed_gap(lq: LQProblem, reference: th.Tensor, planner, device: str) -> th.Tensor:
    """Fraction of the proposal-to-optimum gap closed per observation, planning on ``device``."""
    case = lq_on(lq, device)
    generator = th.Generator(device=device).manual_seed(0)
    result = planner.plan(case.obs, case.problem(), deterministic=True, generator=generator)
    assert on_device(result.actions) or device == "cpu"
    assert float(result.actions.abs().max()) <= 1.0 and int(result.n_fallback) == 0
    assert bool((result.objective >= result.initial_objective - 1e-9).all()), "never-worse broken"
    with th.no_grad():
        j_plan = case.problem().evaluate(case.obs, result.actions)
    j_init = result.initial_objective
    return ((j_plan - j_init) / (reference.to(device) - j_init)).cpu()


@pytest.mark.parametrize("name", sorted(SAMPLING_PLANNERS))
def test_sampling_planners_on_cuda_close_the_gap_as_on_cpu(name: str) -> None:
    """Random streams differ between devices: the plans differ, their quality must not."""
    lq = make_lq(5, n_obs=16, proposal_noise=1.0)  # a poor proposal, which random shooting too can improve on
    reference = lq.reference()
    planner = SAMPLING_PLANNERS[name](lq.horizon)
    cpu_gap = closed_gap(lq, reference, planner, "cpu")
    gpu_gap = closed_gap(lq, reference, planner, DEVICE)
    assert float(cpu_gap.mean()) > 0.5
    assert abs(float(gpu_gap.mean()) - float(cpu_gap.mean())) < 0.15, (gpu_gap.mean(), cpu_gap.mean())


# ------------------------------------------------------------------------------------------------ ensemble fit
def test_ensemble_fit_on_cuda() -> None:
    gen = th.Generator().manual_seed(0)
    n, obs_dim, action_dim = 800, 5, 2
    obs = th.randn(n, obs_dim, generator=gen)
    actions = th.rand(n, action_dim, generator=gen) * 2 - 1
    mix = th.randn(obs_dim + action_dim, obs_dim, generator=gen) / 3
    next_obs = obs + 0.2 * th.tanh(th.cat([obs, actions], dim=1) @ mix)
    rewards = th.sin(obs[:, 0]) + actions[:, 1]
    th.manual_seed(0)
    model = ProbabilisticEnsemble(obs_dim, action_dim, n_members=3, n_elites=2, hidden_sizes=(64, 64)).to(DEVICE)
    trainer = EnsembleTrainer(model, batch_size=64, max_epochs=40)
    data = [t.to(DEVICE) for t in (obs, actions, rewards, next_obs)]
    info = trainer.fit(*data, generator=th.Generator(device=DEVICE).manual_seed(0))
    assert info.improved and info.epochs >= 5 and len(info.elites) == 2 and np.isfinite(info.holdout_mse)
    assert model.is_fitted
    assert_module_on_device(model, "ensemble")  # weights, normalisers, elite indices
    assert_optimizer_on_device(trainer.optimizer, "ensemble optimizer")
    with th.no_grad():
        pred_next, pred_reward, _ = predict_members(model, data[0], data[1])
    assert on_device(pred_next)
    delta_error = (pred_next.mean(0) - data[3]).square().mean() / (data[3] - data[0]).square().mean()
    reward_error = (pred_reward.mean(0) - data[2]).square().mean() / data[2].var()
    assert float(delta_error) < 0.2 and float(reward_error) < 0.2, (float(delta_error), float(reward_error))


# ------------------------------------------------------------------------------------------------ PlannedAgent
def test_planned_agent_with_sac_on_cuda_saved_and_loaded_on_cpu(tmp_path) -> None:
    sac = SAC(
        "MlpPolicy", ENV, learning_starts=100, batch_size=32, buffer_size=2000, seed=0, device=DEVICE,
        policy_kwargs=dict(net_arch=[32, 32]),
    )  # fmt: skip
    sac.learn(300)
    model_kwargs = dict(n_members=3, n_elites=2, hidden_sizes=(32, 32), max_epochs=5)
    planned = PlannedAgent(sac, model_kwargs=model_kwargs, min_transitions=200, progress_bar=False, seed=0)
    assert_module_on_device(planned.dynamics, "PlannedAgent dynamics")
    obs = replay_obs(sac, 16, DEVICE)
    result = planned.plan(obs, deterministic=True)
    assert on_device(result.actions) and int(result.n_fallback) == 0
    assert bool((result.objective >= result.initial_objective - 1e-5).all())
    assert float(result.diagnostics["improvement"].max()) > 0
    actions, _ = planned.predict(obs.cpu().numpy(), deterministic=True)
    assert actions.shape == (16, 3) and np.abs(actions).max() <= 1.0

    planned.save(tmp_path / "planned.zip")  # the SAC agent embedded
    on_cpu = PlannedAgent.load(tmp_path / "planned.zip", device="cpu")
    assert on_cpu.device.type == "cpu"
    assert all(p.device.type == "cpu" for p in on_cpu.dynamics.parameters())
    assert_same_plans(on_cpu.plan(obs.cpu(), deterministic=True), result, atol=1e-4)


# ------------------------------------------------------------------------------------------------ persistence
def test_save_on_cuda_load_on_cpu_and_train_on(cuda_agent: POMP, tmp_path) -> None:
    cuda_agent.save(tmp_path / "agent.zip")
    cuda_agent.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = POMP.load(tmp_path / "agent.zip", env=gym.make(ENV), device="cpu")
    assert loaded.device.type == "cpu"
    for (name, a), b in zip(cuda_agent.policy.state_dict().items(), loaded.policy.state_dict().values()):
        assert b.device.type == "cpu", name
        th.testing.assert_close(b, a.cpu(), rtol=0, atol=0, msg=lambda m, name=name: f"{name}: {m}")
    obs = replay_obs(cuda_agent, 16, "cpu")
    assert_same_plans(plan_with(loaded, obs), plan_with(cuda_agent, obs.to(DEVICE)), atol=1e-4)

    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    n_updates, n_fits = loaded._n_updates, loaded.model_pipeline.n_fits
    loaded.learn(60, reset_num_timesteps=False)  # a refit (every 50 steps), rollouts and updates on the CPU
    assert loaded._n_updates > n_updates and loaded.model_pipeline.n_fits > n_fits
    assert all(bool(th.isfinite(p).all()) for p in loaded.policy.parameters())


# ------------------------------------------------------------------------------------------------ compiled paths
def test_compiled_updates_on_cuda_equal_eager(tiny_pomp_config) -> None:
    """``compile_updates=True`` on the device: the same losses and gradients, and the same short training run."""
    models = []
    for compile_updates in (True, False):
        model = POMP("MlpPolicy", ENV, seed=4, device=DEVICE, compile_updates=compile_updates, **tiny_pomp_config())
        model.learn(130)
        models.append(model)
    compiled, eager = models
    for a, b in zip(compiled.policy.parameters(), eager.policy.parameters()):
        th.testing.assert_close(a, b, rtol=1e-3, atol=2e-4)

    starts = compiled._real_view().sample(compiled.batch_size).observations
    batch = critic_batches(compiled, 1)[0]
    m = compiled
    args = (m.actor, m.critic, m.dynamics, m.termination_fn, m.horizon, m.gamma)
    results = []
    with m.dynamics.frozen_elites():
        for actor_loss, critic_loss in (
            (m.learner.objectives.actor_loss, m.learner.objectives.critic_loss),
            (maac_actor_loss, sac_critic_loss),
        ):
            th.manual_seed(11)  # the compiled losses draw the eager random streams
            loss, _ = actor_loss(starts, *args, m.learner.temperature.value())
            actor_grads = th.autograd.grad(loss, list(m.actor.parameters()))
            q_loss = critic_loss(batch, m.actor, m.critic, m.critic_target, m.learner.temperature.value(), m.gamma)
            critic_grads = th.autograd.grad(q_loss, list(m.critic.parameters()))
            results.append((loss, q_loss, *actor_grads, *critic_grads))
    for c, e in zip(*results):
        assert on_device(c)
        th.testing.assert_close(c, e, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "search, compile_mode", [("parallel", None), ("parallel", "reduce-overhead"), ("line", "reduce-overhead")]
)
def test_compiled_d3p_on_cuda_equals_eager(cuda_agent: POMP, search: str, compile_mode: str | None) -> None:
    """
    ``D3PPlanner(compile=True)`` on POMP's problem on the device equals the eager planner, call after call; with
    ``compile_mode="reduce-overhead"`` the units replay as CUDA graphs (warm-up, recording, replays) and every
    result stays valid after later calls.
    """
    from torch._dynamo.utils import counters

    eager = D3PPlanner(horizon=3, backward="func", search=search)
    compiled = D3PPlanner(horizon=3, compile=True, compile_mode=compile_mode, search=search)
    obs_a, obs_b = replay_obs(cuda_agent, 32, DEVICE).split(16)
    expected_a, expected_b = plan_with(cuda_agent, obs_a, eager), plan_with(cuda_agent, obs_b, eager)
    skips = counters["inductor"]["cudagraph_skips"]
    first = plan_with(cuda_agent, obs_a, compiled)
    for _ in range(3):
        assert_same_plans(plan_with(cuda_agent, obs_a, compiled), expected_a, atol=1e-4)
    other = plan_with(cuda_agent, obs_b, compiled)
    assert_same_plans(other, expected_b, atol=1e-4)
    assert_same_plans(first, expected_a, atol=1e-4)  # not overwritten by the later calls' graphs
    assert on_device(other.actions)
    if compile_mode is not None and DEVICE.startswith("cuda"):
        assert counters["inductor"]["cudagraph_skips"] == skips, "inductor skipped the CUDA graphs (see its log)"
