"""
Saved formats: every older format of a POMP zip and of a PlannedAgent file, recorded in ``tests/data`` (its
README says by which commit and how), loads, acts as recorded and trains on; today's zips say their format.
"""

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_pomp import POMP, DecisionSettings, PlannedAgent
from sb3_pomp.pomp.persistence import SAVE_FORMAT

DATA = Path(__file__).parent / "data"


def test_a_zip_with_the_optimiser_in_the_ensemble_and_the_rule_in_the_planner_loads_plans_and_trains(tmp_path, caplog):
    """A zip of commit 8b6dc19: the ensemble's optimiser saved as ``policy.dynamics.optimizer``, a decision-rule
    setting among the planner's arguments, the entropy bonus in both modes (tests/data/README.md)."""
    data = DATA
    reference = json.loads((data / "pomp_before_issue14.json").read_text())
    obs = np.asarray(reference["observations"], dtype=np.float32)
    with caplog.at_level("INFO", logger="sb3_pomp.pomp"):
        model = POMP.load(data / "pomp_before_issue14.zip", device="cpu")
    # Saved when the bonus was in both modes: it keeps that objective, and says so.
    assert model.policy.planner.rule.settings.entropy_bonus == "always"
    assert "entropy bonus in both modes" in caplog.text
    assert model.dynamics.n_fits.item() == reference["n_fits"] and model.dynamics.elites.tolist() == reference["elites"]
    assert model.model_pipeline.trainer.optimizer.state  # its Adam moments, saved as policy.dynamics.optimizer
    decision = model.policy.planner
    assert decision.rule.settings.conservative_coef == 0.2  # a decision-rule setting in its planner_kwargs
    assert decision.rule.settings is model.decision and model.planner_kwargs == {"n_iterations": 2, "n_step_sizes": 4}
    assert decision.planner.n_iterations == 2 and decision.planner.n_step_sizes == 4
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], reference["planner_actions"], atol=1e-5)
    model.set_planner(None)
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], reference["policy_actions"], atol=1e-6)

    decision, planner_kwargs = DecisionSettings.split(reference["planner_kwargs"])  # recorded in one dict
    model.set_planner("d3p", decision, **planner_kwargs)
    model.set_env(make_vec_env("Hopper-v5", n_envs=1, seed=1))
    model.learn(150)  # warm-up again (no replay buffer saved), then a refit and updates with the planner on
    assert model.dynamics.n_fits.item() > reference["n_fits"] and model._n_updates > 0
    model.save(tmp_path / "after.zip")
    again = POMP.load(tmp_path / "after.zip", device="cpu")
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0])


def test_a_zip_with_the_integer_state_among_the_parameters_loads_predicts_and_trains(tmp_path):
    """A zip of commit 69c6e1e: the ensemble's ``elites`` and ``n_fits`` in ``policy.pth`` (tests/data/README.md)."""
    reference = json.loads((DATA / "pomp_before_issue15.json").read_text())
    obs = np.asarray(reference["observations"], dtype=np.float32)
    model = POMP.load(DATA / "pomp_before_issue15.zip", device="cpu")
    assert model.dynamics.is_fitted and model.dynamics.n_fits.item() == 4  # integer state from the old layout
    assert model.model_pipeline.trainer.optimizer.state  # the ensemble's Adam moments, saved before issue 14
    model.set_planner(None)
    policy_actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy_actions, reference["policy_actions"], atol=1e-5)
    decision, planner_kwargs = DecisionSettings.split(reference["planner_kwargs"])  # recorded in one dict
    model.set_planner("d3p", decision, **planner_kwargs)
    planner_actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(planner_actions, reference["planner_actions"], atol=1e-4)

    model.set_env(make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    # The replay buffer was not saved: warm up again (num_timesteps restarts), refit at agent step 401, update.
    model.learn(150)
    assert model.dynamics.n_fits.item() == 5 and model.model_pipeline.last_fit_timestep == 401 and model._n_updates > 0
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    model.save(tmp_path / "after.zip")
    again = POMP.load(tmp_path / "after.zip", device="cpu")
    assert again.dynamics.n_fits.item() == 5 and th.equal(again.dynamics.elites, model.dynamics.elites)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0])


def test_a_planned_agent_file_with_the_training_arguments_in_the_ensemble_config_loads_plans_and_refits(tmp_path):
    """A PlannedAgent of commit 8b6dc19, saved before the ensemble's trainer was split off (tests/data/README.md):
    the training arguments in its ensemble config go to its trainer."""
    reference = json.loads((DATA / "planned_before_issue14.json").read_text())
    obs = np.asarray(reference["observations"], dtype=np.float32)
    planned = PlannedAgent.load(DATA / "planned_before_issue14.zip", device="cpu")
    assert planned.dynamics.elites.tolist() == reference["elites"] and planned.dynamics.n_fits.item() == 1
    actions, _ = planned.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions, reference["planned_actions"], rtol=0, atol=1e-6)
    trainer = planned.dynamics_trainer
    assert trainer.ensemble is planned.dynamics and trainer.max_epochs == 2 and trainer.batch_size == 256
    assert trainer.weight_decays == pytest.approx((2.5e-5, 6.25e-5, 1e-4))
    assert trainer.holdout_metric == "mse"  # saved before the NLL-scored default: it keeps its rule
    # Saved by this code: the ensemble's config without training arguments, the trainer's apart; same actions.
    planned.save(tmp_path / "again.zip")
    with zipfile.ZipFile(tmp_path / "again.zip") as archive:
        settings = json.loads(archive.read("planned_agent.json"))
    ensemble_keys = {"obs_dim", "action_dim", "n_members", "n_elites", "hidden_sizes", "standardize_targets"}
    assert set(settings["ensemble"]) == ensemble_keys
    # Saved before raw targets were an option: its model standardised them, and still does.
    assert planned.dynamics.standardize_targets is True and settings["ensemble"]["standardize_targets"] is True
    # Format 1 held the decision rule's settings at the top level (its entropy_bonus a bool): now one entry.
    assert planned.decision.entropy_bonus == "always" and planned.decision.conservative_coef == 0.1
    assert settings["format"] == 2 and settings["decision"] == planned.decision.as_dict()
    assert not {"conservative_coef", "entropy_bonus", "uncertainty_coef", "terminal_action"} & set(settings)
    assert settings["trainer"] == trainer.config() and settings["trainer"]["max_epochs"] == 2
    again = PlannedAgent.load(tmp_path / "again.zip")
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], actions)
    # A refit goes on from the loaded model with the saved training settings (max_epochs=2).
    g = th.Generator().manual_seed(0)
    arrays = (th.randn(300, 11, generator=g), th.rand(300, 3, generator=g) * 2 - 1, th.randn(300, generator=g))
    info = again.fit_dynamics((*arrays, arrays[0] + 0.1), min_transitions=200, progress_bar=False, seed=0)
    assert info.improved and info.epochs == 2 and again.dynamics.n_fits.item() == 2


def test_a_zip_with_the_counters_on_the_agent_loads_acts_and_keeps_its_learned_termination(tmp_path):
    """A zip of commit eca803d (save format 1): the refit counters as agent attributes, the trainers' optimisers
    under ``policy.`` (a learned termination rule's included); they go to the model pipeline."""
    reference = json.loads((DATA / "pomp_counters_on_the_agent.json").read_text())
    obs = np.asarray(reference["observations"], dtype=np.float32)
    model = POMP.load(DATA / "pomp_counters_on_the_agent.zip", device="cpu")
    pipeline = model.model_pipeline
    assert (pipeline.n_fits, pipeline.last_fit_timestep) == (
        reference["n_model_fits"],
        reference["last_model_fit_timestep"],
    )
    assert pipeline.n_failed_fits == reference["n_failed_model_fits"] and not hasattr(model, "_n_model_fits")
    assert pipeline.last_termination_fit_info.trained == reference["termination_trained"]
    assert len(pipeline.termination_trainer.optimizer.state) == reference["termination_optimizer_steps"] > 0
    assert pipeline.trainer.optimizer.state and model.termination_fn is model.policy.termination_model
    assert pipeline.trainer.holdout_metric == "mse"  # format 1 keeps the MSE-scored rule it was last refit with
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], reference["planner_actions"], atol=1e-5)
    model.set_planner(None)
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], reference["policy_actions"], atol=1e-6)

    model.set_env(make_vec_env("Hopper-v5", n_envs=1, seed=1))
    model.learn(150)  # warm-up again (no replay buffer saved), then a refit of both models
    assert pipeline.n_fits > reference["n_model_fits"] and model._n_updates > 0
    model.save(tmp_path / "after.zip")
    with zipfile.ZipFile(tmp_path / "after.zip") as archive:
        assert "model_pipeline.termination_trainer.optimizer.pth" in archive.namelist()
    again = POMP.load(tmp_path / "after.zip", device="cpu")
    assert again.model_pipeline.n_fits == pipeline.n_fits
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0])


def test_a_zip_refit_by_the_mse_scored_rule_keeps_it_acts_as_recorded_and_trains_on(tmp_path):
    """A zip of commit 54966d9 (save format 2): its refits scored the holdout by MSE, which was the only rule then;
    it keeps that rule (today's default is the NLL), also after a save by today's code."""
    reference = json.loads((DATA / "pomp_mse_refits.json").read_text())
    obs = np.asarray(reference["observations"], dtype=np.float32)
    model = POMP.load(DATA / "pomp_mse_refits.zip", device="cpu")
    assert model.model_kwargs["holdout_metric"] == "mse" and model.model_pipeline.trainer.holdout_metric == "mse"
    assert model.model_pipeline.n_fits == reference["n_model_fits"]
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], reference["planner_actions"], atol=1e-5)
    model.set_planner(None)
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], reference["policy_actions"], atol=1e-6)
    model.set_env(make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    model.learn(150)  # warm-up again (no replay buffer saved), then a refit by its MSE rule
    assert model.model_pipeline.n_fits > reference["n_model_fits"]
    model.save(tmp_path / "after.zip")
    again = POMP.load(tmp_path / "after.zip", device="cpu")
    assert again.model_pipeline.trainer.holdout_metric == "mse"
    fresh = POMP("MlpPolicy", "Pendulum-v1", device="cpu", learning_starts=10, n_ensemble=2, n_elites=1)
    assert fresh.model_pipeline.trainer.holdout_metric == "nll"


def test_a_zip_says_its_format_and_a_newer_format_is_refused(tmp_path, monkeypatch):
    model = POMP.load(DATA / "pomp_before_issue15.zip", device="cpu")
    model.save(tmp_path / "agent.zip")
    with zipfile.ZipFile(tmp_path / "agent.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["_save_format"] == SAVE_FORMAT and "_n_model_fits" not in data
    assert {"_model_pipeline_state", "_learner_state"} <= set(data)
    monkeypatch.setattr("sb3_pomp.pomp.persistence.SAVE_FORMAT", SAVE_FORMAT - 1)
    with pytest.raises(ValueError, match=rf"save format is {SAVE_FORMAT}, this sb3_pomp reads up to {SAVE_FORMAT - 1}"):
        POMP.load(tmp_path / "agent.zip", device="cpu")
