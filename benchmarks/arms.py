"""
The arms of the learning studies: what agent each arm trains on a task, with which hyper-parameters
(``hyperparams/pomp.yml`` for the POMP arms, the RL Zoo's for SAC and CrossQ) and compile setting, shared by the
study runner (:mod:`benchmarks.study`) and the scripts that load its runs and snapshots.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path
from typing import Any, NamedTuple

from benchmarks.common import CHECKOUT as REPO

ARMS = (
    "pomp",
    "maac",
    "sac",
    "crossq",
    "pomp-nobonus",
    "maac-mbpo",
    "maac-mbpo-ent1",
    "maac-mbpo-np20",
    "maac-mbpo-nll",
    "maac-mbpo-nll-h1",
    "maac-mbpo-nll-np20",
    "pomp-learned",
    "pomp-rule",
    "maac-mbpo-nll-k5",
    "maac-mbpo-nll-ln",
    "maac-mbpo-nll-k5-np20",
    "maac-mbpo-nll-k5-np20-ln",
    "mbpo",
    "mbpo-raw",
    "mbpo-k5",
    "mbpo-k5-maac",
)
#: The arms that are POMP agents, and what each changes in the decision rule's settings (``decision``; ``None``: no
#: planner).
POMP_ARMS: dict[str, dict[str, Any] | None] = {
    "pomp": {},
    "maac": None,
    "pomp-nobonus": {"entropy_bonus": "never"},
    # Issue 31's A/B on the learner (MAAC: the planner off). The ``-mbpo`` arms run code with MBPO's model data
    # (a refit keeps its first epoch on the new data; the model buffer is FIFO over 4 refits), which the plain
    # ``pomp``/``maac`` runs of the first studies predate; their names keep those runs' files apart. maac-mbpo,
    # -ent1 and -np20 score the refits' holdout by MSE (MBPO's), maac-mbpo-nll by NLL (today's default).
    "maac-mbpo": None,
    "maac-mbpo-ent1": None,
    "maac-mbpo-np20": None,
    "maac-mbpo-nll": None,
    "maac-mbpo-nll-h1": None,
    "maac-mbpo-nll-np20": None,
    "maac-mbpo-nll-k5": None,
    "maac-mbpo-nll-ln": None,
    "maac-mbpo-nll-k5-np20": None,
    "maac-mbpo-nll-k5-np20-ln": None,
    "mbpo": None,
    "mbpo-raw": None,
    "mbpo-k5": None,
    "mbpo-k5-maac": None,
    # Issue 33: POMP with the learned termination rule where pomp.yml's env has a written one (the pomp arm's).
    "pomp-learned": {},
    # ... and its control: the pomp arm itself (the written rule), under a name that keeps the first studies' files.
    "pomp-rule": {},
}
#: What each POMP arm changes in ``pomp.yml``'s other arguments: MBPO's MSE-scored refits (the rule the hopper_ab
#: runs had), MBPO's target entropy (-1 on Hopper), MBPO's 20 policy updates per env step.
_MSE_REFITS = {"model_kwargs": {"holdout_metric": "mse"}}
# Issue 31's later changes, each defined once and composed by the arms that stack them (see ARM_KWARGS' comments).
_K5_ROLLOUTS: dict[str, Any] = {"rollout_length": (5000, 15000, 1, 5)}
_NP20: dict[str, Any] = {"n_policy_updates": 20}
# MBPO's Hopper schedule [20, 150, 1, 15] (epochs of 1000 steps counted after its 5000 exploration steps, floored:
# length floor(1 + (epoch - 20) * 14 / 130), constant within an epoch) in rollout_length_at's env steps from 0, which
# interpolates linearly and rounds: each length starts within 501 steps (two refits) of MBPO's (2 at 34.8k against
# 35k, 6 at 71.9k against 72k, 15 at 155.5k against 155k; tests/test_study.py checks it).
_MBPO_HOPPER_LENGTHS = (30_143, 160_143, 1, 15)
_LN_CRITIC: dict[str, Any] = {"policy_kwargs": {"critic_layer_norm": True}}
_MBPO: dict[str, Any] = {
    "horizon": 1,
    **_NP20,
    "target_entropy": -1.0,
    "model_kwargs": {**_MSE_REFITS["model_kwargs"], "bootstrap": True},
    "actor_grad_clip_value": None,
    "rollout_length": _MBPO_HOPPER_LENGTHS,
}
ARM_KWARGS: dict[str, dict[str, Any]] = {
    "maac-mbpo": _MSE_REFITS,
    "maac-mbpo-ent1": {**_MSE_REFITS, "target_entropy": -1.0},
    "maac-mbpo-np20": {**_MSE_REFITS, "target_entropy": -1.0, "n_policy_updates": 20},
    # The actor's loss alone: H = 1 makes the MAAC loss SAC's (-min Q(s, pi(s)) + alpha log pi on real states, no
    # gradient through the model): is the pathwise gradient through the model what holds Hopper back?
    "maac-mbpo-nll-h1": {"horizon": 1},
    # MBPO's update rate (20 critic and actor updates per env step) with MBPO's target entropy, on today's default.
    "maac-mbpo-nll-np20": {"target_entropy": -1.0, "n_policy_updates": 20},
    # Model rollouts of up to 5 steps from the first refit on (1 at 5k, linear to 5 at 15k; pomp.yml's Hopper
    # schedule, MBPO's, stays at 1 until 20k): the critic then learns from the current policy's own next states
    # under the model, where its bias sits (docs/results.md, "Where the critic's bias sits").
    "maac-mbpo-nll-k5": _K5_ROLLOUTS,
    # Layer normalisation in the critic's hidden layers (RLPD's, DroQ's): the critic's values at 10k-12k reach 800-900
    # where the policy's real discounted value is about 100, and the temperature follows them to 0.2-1.2 (SAC's on
    # HalfCheetah: 0.01-0.3); a layer-normalised critic cannot extrapolate that far off its data.
    "maac-mbpo-nll-ln": _LN_CRITIC,
    # MBPO's update rate (20 critic and actor updates per env step) on top of the longer rollouts, its only change
    # from maac-mbpo-nll-k5: with the critic unbiased at 20k there, is the pace of policy improvement per env step
    # what limits the learner? (The target entropy stays -3: -1 gave no lift on one-step rollouts.)
    "maac-mbpo-nll-k5-np20": {**_K5_ROLLOUTS, **_NP20},
    # ... and a layer-normalised critic on top: at 20 updates per step the twin critic overshot on both seeds by 10k
    # (values 868 and 6371 where the policy's real discounted value is about 100-200) before it came back from 11k
    # (docs/results.md). Does the bound on its extrapolation (RLPD's, DroQ's) keep the pace without the overshoot?
    "maac-mbpo-nll-k5-np20-ln": {**_K5_ROLLOUTS, **_NP20, **_LN_CRITIC},
    # MBPO itself, as closely as sb3_pomp's parts allow (jannerm/mbpo's Hopper config): SAC's actor loss (H = 1),
    # 20 updates per env step, target entropy -1, each member on its own bootstrap resample, the holdout scored by
    # MSE, no clipping of the actor's gradients, MBPO's rollout-length schedule (_MBPO_HOPPER_LENGTHS: 1 until 35k).
    # What is left different: standardised model targets, evaluation of 10 episodes. If this arm learns no faster
    # than the others, the gap to MBPO's published pace is not in any setting the A/B can reach. (hopper_ab8 ran it
    # with a constant length of 1 to 20k: the same run, since the schedule is 1 until 29.6k.)
    "mbpo": _MBPO,
    # ... and MBPO's raw model targets (its bnn.py standardises the inputs only): the holdout MSE that picks the
    # elites and scores the snapshots, the NLL and the log-variance bounds in env units. The last departure of the
    # mbpo arm from MBPO's model that sb3_pomp can switch off.
    "mbpo-raw": {**_MBPO, "model_kwargs": {**_MBPO["model_kwargs"], "standardize_targets": False}},
    # ... and the k5 arm's rollouts (1 at 5k, 5 from 15k) in place of MBPO's schedule (1 until 35k): the mbpo runs
    # jumped from at most 1000-2000 to 2000-3300 as soon as their rollouts grew past one step at 44k-49k
    # (hopper_ab8_75k). Does MBPO's learner jump as soon as its rollouts are long, at 15k-30k?
    "mbpo-k5": {**_MBPO, **_K5_ROLLOUTS},
    # ... and MAAC's actor loss as POMP trains it (H = 3 through the model, the authors' clip of the actor's gradients
    # by value 5.0) in place of SAC's: the learner a POMP agent with MBPO's settings would have (issue 31, item 3).
    "mbpo-k5-maac": {**_MBPO, **_K5_ROLLOUTS, "horizon": 3, "actor_grad_clip_value": 5.0},
    "pomp-learned": {"termination_fn": "learned"},
}
#: The arms evaluated with their planner too.
PLANNER_ARMS = tuple(arm for arm, planner in POMP_ARMS.items() if planner is not None)
#: The arms whose unfinished runs ``pack`` keeps: those too expensive to re-run from their seed (a CrossQ step
#: costs about 30 SAC steps).
PACKED_ARMS = (*POMP_ARMS, "crossq")
# Every arm's replay buffer holds the paper's whole budget (no run here is longer), so no buffer ever
# wraps and the pickled checkpoint holds no empty capacity. The zoo's 1M default never wraps either.
BUFFER_SIZE = 100_000


def arm_of(run: str) -> str:
    """The arm of a run's :attr:`RunSpec.name` (``arm[_tag]_seed``; arm names have no underscore)."""
    return run.split("_", 1)[0]


# ---------------------------------------------------------------------------------------------- configuration
def _yaml_entry(path: Path, env_id: str) -> dict[str, Any]:
    import yaml

    with path.open() as f:
        config = yaml.safe_load(f)
    for key in (env_id, env_id.replace("-v5", "-v4"), "default"):
        if key in config:
            return dict(config[key])
    raise KeyError(f"{path} has no entry for {env_id} (nor its -v4 entry, nor 'default').")


def _zoo_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """
    The RL Zoo's hyper-parameters of ``algo`` for ``env_id`` (the zoo has only ``-v4`` MuJoCo entries).

    The file is read without importing ``rl_zoo3``, which would replace gymnasium's ``TimeLimit`` with its own
    subclass and so give this arm a slightly different env from the POMP arms.
    """
    import importlib.util

    found = importlib.util.find_spec("rl_zoo3")
    if found is None or not found.submodule_search_locations:
        raise ModuleNotFoundError("rl_zoo3 is needed for the zoo's hyper-parameters: pip install -e '.[zoo]'")
    zoo_dir = Path(list(found.submodule_search_locations)[0])
    entry = _yaml_entry(zoo_dir / "hyperparams" / f"{algo}.yml", ZOO_STAND_INS.get(env_id, env_id))
    if isinstance(entry.get("policy_kwargs"), str):
        entry["policy_kwargs"] = eval(entry["policy_kwargs"], {"dict": dict})  # the zoo's own convention
    return entry


def pomp_hyperparams(env_id: str) -> dict[str, Any]:
    """POMP's arguments for ``env_id`` from this checkout's ``hyperparams/pomp.yml`` (as the zoo reads it)."""
    entry = _yaml_entry(REPO / "hyperparams" / "pomp.yml", env_id)
    if isinstance(entry.get("rollout_length"), list):
        entry["rollout_length"] = tuple(entry["rollout_length"])
    for key in ("planner_kwargs", "policy_kwargs", "model_hidden_sizes"):
        if isinstance(entry.get(key), str):
            entry[key] = ast.literal_eval(entry[key]) if key == "model_hidden_sizes" else eval(entry[key])
    return entry


#: Tasks the RL Zoo has no SAC / CrossQ entry for, and the entry that stands in: the DeepMind Control Suite's
#: cheetah takes HalfCheetah-v4's (its MuJoCo counterpart, the same kind of body and reward for running forward).
ZOO_STAND_INS = {"dm_control/cheetah-run-v0": "HalfCheetah-v4"}


def study_env_maker(env_id: str) -> Any:
    """
    What ``make_vec_env`` builds every arm's envs from: the id itself for gymnasium's tasks (``gym.make``, as the
    zoo does), or for ``dm_control/`` ids :func:`sb3_pomp.dmc.make_env` (the suite registered through shimmy, its
    dict observations flattened), so that all arms see the same flat observations.
    """
    from sb3_pomp.dmc import is_dm_control_id, make_env

    return functools.partial(make_env, env_id) if is_dm_control_id(env_id) else env_id


def study_env_kwargs(env_id: str) -> dict[str, Any]:
    """
    The env options of ``pomp.yml`` for ``env_id`` (e.g. MBPO's truncated Ant/Humanoid observations), applied
    to every arm's training and evaluation envs so that all arms learn the same task.
    """
    return dict(pomp_hyperparams(env_id).get("env_kwargs") or {})


def make_agent(arm: str, env_id: str, env: Any, seed: int, buffer_size: int = BUFFER_SIZE, **overrides: Any) -> Any:
    """A fresh agent of ``arm`` on ``env`` (see the module docstring); ``overrides`` go to POMP (e.g. compile)."""
    if overrides and arm not in POMP_ARMS:
        raise ValueError(f"overrides {sorted(overrides)} apply to the POMP arms {sorted(POMP_ARMS)} only, not {arm!r}")
    if arm in POMP_ARMS:
        from sb3_pomp import POMP

        entry, arm_kwargs = pomp_hyperparams(env_id), ARM_KWARGS.get(arm, {})
        kwargs = {**entry, **arm_kwargs, **overrides}
        for key in ("policy_kwargs", "model_kwargs"):  # an arm changes the named entries of pomp.yml's dicts
            if key in arm_kwargs:
                kwargs[key] = {**(entry.get(key) or {}), **arm_kwargs[key], **(overrides.get(key) or {})}
        planner_change = POMP_ARMS[arm]
        if planner_change is None:
            kwargs["planner"], kwargs["planner_kwargs"] = None, None
        elif planner_change:
            kwargs["decision"] = {**(kwargs.get("decision") or {}), **planner_change}
        # The runner builds the envs (study_env_maker, study_env_kwargs): the entry's env options are applied there.
        kwargs.pop("n_timesteps", None), kwargs.pop("env_kwargs", None), kwargs.pop("env_wrapper", None)
        policy = kwargs.pop("policy", "MlpPolicy")
        return POMP(policy, env, seed=seed, **{**kwargs, "buffer_size": buffer_size})
    if arm in ("sac", "crossq"):
        if arm == "sac":
            from stable_baselines3 import SAC as cls  # noqa: N813
        else:
            from sb3_contrib import CrossQ as cls  # noqa: N813
        kwargs = _zoo_hyperparams(arm, env_id)
        zoo_timesteps = int(float(kwargs.pop("n_timesteps", 0)))
        unsupported = sorted(set(kwargs) & {"normalize", "env_wrapper", "n_envs", "frame_stack", "callback"})
        if unsupported:
            raise ValueError(f"the zoo's {arm} entry for {env_id} sets {unsupported}, which this runner does not apply")
        linear = zoo_linear_rate(kwargs.get("learning_rate"), zoo_timesteps)
        if linear is not None:
            kwargs["learning_rate"] = linear.at(0)
        policy = kwargs.pop("policy", "MlpPolicy")
        agent = cls(policy, env, seed=seed, **{**kwargs, "buffer_size": buffer_size})
        agent.zoo_linear_rate = linear  # saved with the agent, so that a resumed run goes on with it
        return agent
    raise ValueError(f"unknown arm {arm!r}; choose from {ARMS}")


class ZooLinearRate(NamedTuple):
    """
    The RL Zoo's ``lin_<value>`` learning rate: ``initial * (1 - t / n_timesteps)`` at env step ``t`` of a run of
    the zoo's budget ``n_timesteps``. A study run learns in chunks between evaluations, where SB3's progress
    (``1 - t / total`` of one ``learn`` call) restarts at every chunk, so :func:`follow_zoo_rate` sets the rate of
    the chunk's first step as a constant before each chunk instead: the zoo's schedule to within one chunk.
    """

    initial: float
    n_timesteps: int

    def at(self, timestep: int) -> float:
        return self.initial * max(0.0, 1.0 - timestep / self.n_timesteps)


def zoo_linear_rate(learning_rate: Any, n_timesteps: int) -> ZooLinearRate | None:
    """The zoo's ``"lin_7.3e-4"`` as a :class:`ZooLinearRate` over its ``n_timesteps``; ``None`` for a number.

    :raises ValueError: For another string, or a linear rate without the entry's ``n_timesteps``.
    """
    if not isinstance(learning_rate, str):
        return None
    if not learning_rate.startswith("lin_") or n_timesteps <= 0:
        raise ValueError(
            f"zoo learning_rate {learning_rate!r} (n_timesteps {n_timesteps}): only 'lin_<value>' is known"
        )
    return ZooLinearRate(float(learning_rate[len("lin_") :]), int(n_timesteps))


def follow_zoo_rate(agent: Any) -> None:
    """Before a chunk of learning: an SAC/CrossQ agent with a :class:`ZooLinearRate` gets its rate at the agent's
    step as a constant (agents without one are left as they are)."""
    from stable_baselines3.common import utils

    linear = getattr(agent, "zoo_linear_rate", None)
    if linear is None:
        return
    agent.learning_rate = ZooLinearRate(*linear).at(int(agent.num_timesteps))
    # SB3 >= 2.7 has FloatSchedule (its get_schedule_fn warns there); older versions only get_schedule_fn.
    schedule = getattr(utils, "FloatSchedule", None) or utils.get_schedule_fn
    agent.lr_schedule = schedule(agent.learning_rate)


def agent_class(arm: str) -> Any:
    """The algorithm class an arm's agents (and snapshots) are: POMP for the POMP arms, else SAC or CrossQ."""
    if arm in POMP_ARMS:
        from sb3_pomp import POMP

        return POMP
    if arm == "sac":
        from stable_baselines3 import SAC

        return SAC
    from sb3_contrib import CrossQ

    return CrossQ


#: The values of a study's ``compile_updates``.
COMPILE_CHOICES = ("off", "auto")


def resolve_compile_updates(choice: str, environ: dict[str, str] | None = None) -> tuple[bool | str, str]:
    """
    The ``compile_updates`` a POMP/MAAC run uses on this machine, and a line for its log.

    :param choice: ``"off"`` (eager) or ``"auto"``: the whole update as one ``torch.compile`` graph
        (``"update"``) when a C++ compiler is on the ``PATH``, eager otherwise (said in the line). Compiled and
        eager updates agree up to float rounding (``tests/test_compile.py``), so a run may go on either way.
    :param environ: The environment to look for the compiler in (default: ``os.environ``).
    """
    from sb3_pomp.torch_compile import find_cpp_compiler

    if choice not in COMPILE_CHOICES:
        raise ValueError(f"compile_updates must be one of {COMPILE_CHOICES}, got {choice!r}")
    if choice == "off":
        return False, "compile_updates: eager (the study's 'off')"
    found = find_cpp_compiler(environ)
    if found is None:
        return False, "compile_updates: eager (the study asks for 'auto', but no C++ compiler is on the PATH)"
    return "update", f"compile_updates: 'update' (each update one torch.compile graph; C++ compiler {found})"
