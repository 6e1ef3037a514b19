"""
Learning studies that outlive a session: several arms x seeds on one task, run in the background from a fixed
commit, checkpointed after every evaluation, resumed with one command, reported with another.

    python -m benchmarks.study start  --study hopper --jobs 2   # worktree at HEAD, one nice'd lane per core
    python -m benchmarks.study resume --study hopper --jobs 2   # go on, from the commit the study started on
    python -m benchmarks.study resume --study hopper --jobs 1 --runs sac_0   # a lane for some runs only
    python -m benchmarks.study status --study hopper            # steps, last evaluations, s per 1k, time left
    python -m benchmarks.study stop   --study hopper            # stop the lanes (resumable at once)
    python -m benchmarks.study pack   --study hopper            # unfinished POMP/MAAC/CrossQ runs -> results/resume/
    python -m benchmarks.study report --study hopper            # PNG, table every 10k steps, wall cost
    python -m benchmarks.study run --study hopper --run sac_0   # one of a study's runs, foreground (as a lane runs it)
    python -m benchmarks.study run --env Hopper-v5 --arm sac --seed 0 --steps 100000   # a run outside any study
    python -m benchmarks.study start  --study hopper_ab8_75k    # again, on HEAD: the machine file keeps the old commit
    python -m benchmarks.study fork --study hopper_sac_long --from-study hopper --from-run sac_0   # go on longer
    python -m benchmarks.study fork --study hopper_ab8_h3 --runs mbpo_0 --from-study hopper_ab8_75k --from-run mbpo_0 \
        --from-pack pack.tar.xz   # from a pack (git show 3ef350f:benchmarks/results/resume/Hopper-v5_mbpo_0.tar.xz)
    python -m benchmarks.study start  --study halfcheetah_nobonus --jobs 1   # the pomp-nobonus arm, seeds 0-2

Arms (all at the same evaluation protocol):

* ``pomp``: POMP as ``hyperparams/pomp.yml`` configures it for the task (what ``rl_zoo3.train --algo pomp``
  trains, D3P in the data-collection loop);
* ``maac``: the same agent with ``planner=None``;
* ``pomp-nobonus``: ``pomp`` without the entropy bonus ``-alpha log pi`` in D3P's objective in data collection
  too (``decision=dict(entropy_bonus="never")``; ``pomp`` has it there, as the authors train, and plans without it at
  evaluation): whether the exploration the bonus adds helps or hurts learning (its own studies);
* ``sac``: SB3 SAC with the RL Zoo's hyper-parameters for the task (its ``-v4`` entry);
* ``crossq``: sb3-contrib CrossQ with the RL Zoo's hyper-parameters.

Protocol: every ``eval_freq`` (1000) env steps, ``n_eval`` (10) deterministic full-length episodes of the
policy alone on a separate env; the ``pomp`` arm also every 5000 steps 5 episodes of its full decision rule
(the planner at evaluation settings). Each evaluation re-seeds the evaluation env from (seed, step), so the
evaluation episodes do not depend on what ran before (a resumed run evaluates the same episodes). Training
wall time (``wall_s``, cumulative, evaluations and checkpoints excluded) and evaluation time (``eval_s``) are
recorded apart.

Training log: the run's SB3 logger writes every dump (every 4 episodes, and at the end of every evaluation
interval) of its numeric ``train/``, ``planner/``, ``model/``, ``rollout/`` and ``reliability/`` values to
``benchmarks/results/trainlog_<env>_<run>.csv``: the critic and actor losses, the temperature, the model's
holdout MSE at each refit, the training episodes' returns and, for the ``pomp`` arm, the D3P improvement
the model claims during data collection (``planner/improvement``) and the step size it picks. Evaluation
decisions stay out of it. (Runs of a study started before this log existed have none.)

Compilation: a study's ``compile_updates`` (``"off"``, or ``"auto"`` for the HalfCheetah study) makes each
POMP/MAAC update one ``torch.compile`` graph where a C++ compiler is found; each process's choice is
printed to the run's log and kept in its checkpoint meta (``compile_updates``: ``[timestep, mode]``).

Exact resume: training advances in ``learn()`` calls of ``eval_freq`` steps; between two calls the agent,
its replay buffer, the RNG states and the training env's simulator state (:mod:`sb3_pomp.envstate`) are
saved, so a run killed at any moment loses at most one evaluation interval and continues in a new process
as if it had never stopped (POMP's model buffer, the last 4 refits' rollouts, is saved beside the checkpoint
with ``save_model_buffer``). A packed checkpoint leaves the model buffer out (43 MB per run on Hopper at
rollout length 1, too large to commit at every session's end): a run resumed from a pack regenerates it at its
next refit and holds 1, 2, then 3 refits' rollouts instead of 4 for the 750 steps after that refit, so it is not
bit for bit the uninterrupted run there (it is the same algorithm; each such resume is logged in the run's log).
A pack keeps the replay buffer's next observations only where they are not the next row's observation (restored
exactly by ``unpack``; a fifth of a Hopper pack).

A study runs from the commit it was started on (a ``git worktree`` outside the repository, recreated from
the recorded commit when missing), so code changed meanwhile does not change it. CSVs and the study's
machine file go to ``benchmarks/results/``; checkpoints and logs to ``$SB3_POMP_STUDY_DIR`` (default
``benchmarks/results/checkpoints/``, not tracked by git). ``pack`` copies the latest checkpoints of the
unfinished POMP and MAAC runs (hours of compute each) into ``benchmarks/results/resume/`` (tracked), and
``resume`` unpacks them first, so a study goes on from a fresh clone on a new machine.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import io
import json
import os
import pickle
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.arms import (
    ARM_KWARGS,
    ARMS,
    BUFFER_SIZE,
    COMPILE_CHOICES,
    PACKED_ARMS,
    POMP_ARMS,
    agent_class,
    follow_zoo_rate,
    make_agent,
    resolve_compile_updates,
    study_env_kwargs,
    study_env_maker,
)
from benchmarks.common import CHECKOUT as REPO
from benchmarks.common import RESULTS, default_checkpoints, env_file_name
from benchmarks.study_report import report

CSV_COLUMNS = ["algo", "seed", "timestep", "mean_return", "std_return", "wall_s", "decision", "eval_s"]


@dataclass(frozen=True)
class RunSpec:
    """One (arm, seed) of a study and its env-step budget."""

    arm: str
    seed: int
    steps: int
    #: Distinguishes runs of the same arm and seed outside the learning study (e.g. ``"long"``).
    tag: str = ""
    buffer_size: int = BUFFER_SIZE
    #: Agent arguments that replace the arm's at the start and the checkpoint's saved ones at every resume, as
    #: ``(name, value)`` pairs: a run continued under a setting its first part did not have (recorded in its meta).
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def name(self) -> str:
        return f"{self.arm}_{self.tag}_{self.seed}" if self.tag else f"{self.arm}_{self.seed}"


@dataclass(frozen=True)
class Study:
    """A task and its runs, in the order the lanes take them up."""

    name: str
    env_id: str
    runs: tuple[RunSpec, ...]
    #: ``compile_updates`` of the POMP/MAAC arms (:func:`resolve_compile_updates`): ``"off"`` or ``"auto"``.
    compile_updates: str = "off"


def _interleave(env_steps: dict[str, int], seeds: dict[str, tuple[int, ...]], order: list[tuple[str, int]]) -> tuple:
    return tuple(RunSpec(arm, seed, env_steps[arm]) for arm, seed in order if seed in seeds[arm])


# Issue 11's plan: POMP and MAAC 3 seeds to 30k, SAC 3 seeds to 100k, CrossQ one seed to 30k (a reference:
# its zoo config costs ~30x a SAC step). SAC seed 0 first: its checkpoints and replay buffer also feed the
# fixed-policy planning study (benchmarks/offline_planning.py).
_ORDER = [("sac", 0), ("pomp", 0), ("maac", 0), ("pomp", 1), ("maac", 1), ("sac", 1), ("pomp", 2), ("maac", 2)]
_ORDER += [("sac", 2), ("crossq", 0)]
_SEEDS = {"pomp": (0, 1, 2), "maac": (0, 1, 2), "sac": (0, 1, 2), "crossq": (0,)}
_STEPS = {"pomp": 30_000, "maac": 30_000, "sac": 100_000, "crossq": 30_000}


def _hopper_ab(name: str, *arms: str, steps: int = 20_000) -> Study:
    """One of issue 31's A/B studies on Hopper-v5: each arm's seeds 0 and 1 in turn, updates compiled."""
    return Study(
        name, "Hopper-v5", tuple(RunSpec(arm, seed, steps) for arm in arms for seed in (0, 1)), compile_updates="auto"
    )


STUDIES = {
    "hopper": Study("hopper", "Hopper-v5", _interleave(_STEPS, _SEEDS, _ORDER)),
    # Started after the Hopper study, so with what that study lacked: each update compiled where a C++ compiler
    # is found (the "compile_updates for the long POMP runs if it is faster": 0.67x eager on one core).
    "halfcheetah": Study("halfcheetah", "HalfCheetah-v5", _interleave(_STEPS, _SEEDS, _ORDER), compile_updates="auto"),
    # The fixed policies of the offline planning study (issue 12): SAC seed 0 on toward 300k steps, forked
    # from the learning study's sac_0 (identical up to its 100k: a buffer that never wraps samples the same).
    "hopper_sac_long": Study(
        "hopper_sac_long", "Hopper-v5", (RunSpec("sac", 0, 300_000, tag="long", buffer_size=300_000),)
    ),
    # D3P's entropy bonus in data collection (the authors' objective, kept by the ``pomp`` arm) against none,
    # on the task where POMP's planner helps its policy: compared with the halfcheetah study's pomp and maac runs
    # (same seeds, protocol and compilation; its CSVs sit beside theirs and enter the same report).
    "halfcheetah_nobonus": Study(
        "halfcheetah_nobonus",
        "HalfCheetah-v5",
        tuple(RunSpec("pomp-nobonus", seed, _STEPS["pomp"]) for seed in _SEEDS["pomp"]),  # as the pomp arm's
        compile_updates="auto",
    ),
    # Issue 31's A/B on the shared learner, on Hopper with the planner off: MBPO's model data (maac-mbpo), plus
    # MBPO's target entropy -1 (maac-mbpo-ent1); the hopper study's maac seeds 0-1 are the control. Seed 0 of both
    # arms first, side by side, then seed 1.
    "hopper_ab": Study(
        "hopper_ab",
        "Hopper-v5",
        tuple(RunSpec(arm, seed, 20_000) for seed in (0, 1) for arm in ("maac-mbpo", "maac-mbpo-ent1")),
        compile_updates="auto",
    ),
    # Its third part, on today's default: the MAAC actor loss against SAC's (H = 1), then MBPO's update rate
    # (N_p = 20, target entropy -1); seeds 0 and 1 of each, the H = 1 arm first (it costs less).
    "hopper_ab3": _hopper_ab("hopper_ab3", "maac-mbpo-nll-h1", "maac-mbpo-nll-np20"),
    # Issue 33, item 4: POMP against SAC on a DeepMind Control Suite task, one seed each to 30k (SAC first: minutes).
    "dmc_cheetah": Study(
        "dmc_cheetah",
        "dm_control/cheetah-run-v0",
        (RunSpec("sac", 0, 30_000), RunSpec("pomp", 0, 30_000)),
        compile_updates="auto",
    ),
    # Its sequel: MBPO's model data with the refits' holdout scored by NLL (maac-mbpo-nll, today's default) against
    # maac-mbpo (scored by MSE, MBPO's), which left the variance untrained on small data; seeds 0 and 1.
    "hopper_ab2": _hopper_ab("hopper_ab2", "maac-mbpo-nll"),
    # Its fourth part: model rollouts longer than one step from the first refit on (the critic's bias sits on the
    # current policy's own states, which one-step rollouts from the buffer never reach); seeds 0 and 1.
    "hopper_ab4": _hopper_ab("hopper_ab4", "maac-mbpo-nll-k5"),
    # hopper_ab4's two runs continued from their 20k checkpoints to 30k (the same run names, so the same files): does
    # the lift of the longer rollouts grow after 20k, as CrossQ's did? On the code of this study's start commit, whose
    # default training path is hopper_ab4's (the changes since are options that are off).
    "hopper_ab4_30k": _hopper_ab("hopper_ab4_30k", "maac-mbpo-nll-k5", steps=30_000),
    # ... and on to 50k (issue 31, item 3): MBPO's learner lifted at 44k-50k, as soon as its rollouts grew past one
    # step (hopper_ab8_75k, hopper_ab8_len1). Does the paper's learner with rollouts of up to 5 steps (N_p = 10,
    # target entropy -|A|, MAAC's H = 3) lift there too? The same runs from their 30k checkpoints, on later code
    # whose default training path is theirs (the options added since are off).
    "hopper_ab4_50k": _hopper_ab("hopper_ab4_50k", "maac-mbpo-nll-k5", steps=50_000),
    # ... and a layer-normalised critic (arm maac-mbpo-nll-ln), against maac-mbpo-nll (hopper_ab2) on the same seeds.
    "hopper_ab5": _hopper_ab("hopper_ab5", "maac-mbpo-nll-ln"),
    # ... and MBPO's 20 updates per env step on top of the longer rollouts (arm maac-mbpo-nll-k5-np20), against
    # maac-mbpo-nll-k5 (hopper_ab4) on the same seeds.
    "hopper_ab6": _hopper_ab("hopper_ab6", "maac-mbpo-nll-k5-np20"),
    # ... and the same with a layer-normalised critic (arm maac-mbpo-nll-k5-np20-ln): hopper_ab6's critic overshot.
    "hopper_ab7": _hopper_ab("hopper_ab7", "maac-mbpo-nll-k5-np20-ln"),
    # ... and MBPO's own settings as far as they go (arm mbpo): is the gap to MBPO's pace in a setting at all?
    "hopper_ab8": _hopper_ab("hopper_ab8", "mbpo"),
    # ... and MBPO's raw model targets on top (arm mbpo-raw), against mbpo on the same seeds.
    "hopper_ab9": _hopper_ab("hopper_ab9", "mbpo-raw"),
    # ... and MBPO's learner with the k5 arm's rollouts (arm mbpo-k5) from the start, to 30k.
    "hopper_ab10": _hopper_ab("hopper_ab10", "mbpo-k5", steps=30_000),
    # ... and with MAAC's actor loss (H = 3, arm mbpo-k5-maac) on the same seeds: does the pathwise loss through the
    # model keep what SAC's loss gets from MBPO's learner?
    "hopper_ab11": _hopper_ab("hopper_ab11", "mbpo-k5-maac", steps=30_000),
    # hopper_ab8's two runs continued from their 20k checkpoints to 75k, where MBPO's published Hopper pace is known
    # (a PyTorch port of jannerm/mbpo: about 3100 at 75k), with MBPO's rollout-length schedule (1 until 35k, 6 at 75k;
    # the arm's, which the runs' first 20k, at a constant length of 1, were identical to).
    "hopper_ab8_75k": Study(
        "hopper_ab8_75k",
        "Hopper-v5",
        tuple(
            RunSpec("mbpo", seed, 75_000, overrides=(("rollout_length", ARM_KWARGS["mbpo"]["rollout_length"]),))
            for seed in (0, 1)
        ),
        compile_updates="auto",
    ),
    # The counterfactual of hopper_ab8_75k's jump: both of its runs evaluated at most 1487 / 2005 while they rolled one
    # step (to 49k / 44k, the lanes' lost override) and 2007-3184 at once when MBPO's schedule gave them 3. Forked
    # from their packs at 48k / 43k (the model buffer regenerated from the model), they go on 5k steps at a constant
    # rollout length of 1: does the jump come without the longer rollouts? (Tagged runs: their CSVs stay out of the
    # task's report.)
    "hopper_ab8_len1": Study(
        "hopper_ab8_len1",
        "Hopper-v5",
        tuple(
            RunSpec("mbpo", seed, steps, tag="len1", overrides=(("rollout_length", 1),))
            for seed, steps in ((0, 53_000), (1, 48_000))
        ),
        compile_updates="auto",
    ),
    # ... and the lift's other counterfactual: the same packs at 48k / 43k forked into MAAC's actor loss as POMP trains
    # it (H = 3, the authors' clip 5.0) with MBPO's schedule (length 3 from the first refit), 5k steps as len1: does
    # the pathwise loss through the model share the jump that SAC's loss (H = 1) made there? Forked with
    # ``fork --from-pack`` from the packs in 3ef350f (see docs/results.md).
    "hopper_ab8_h3": Study(
        "hopper_ab8_h3",
        "Hopper-v5",
        tuple(
            RunSpec(
                "mbpo",
                seed,
                steps,
                tag="h3",
                overrides=(
                    ("horizon", 3),
                    ("actor_grad_clip_value", 5.0),
                    ("rollout_length", ARM_KWARGS["mbpo"]["rollout_length"]),
                ),
            )
            for seed, steps in ((0, 53_000), (1, 48_000))
        ),
        compile_updates="auto",
    ),
    # Issue 33, item 2: the learned termination rule where a written one exists. InvertedPendulum 3 seeds to 15k
    # (the first study's pomp runs, with the rule, reached 1000 in 3 of 3), then Hopper seed 0 to 20k with the
    # learned rule and with the written one (arm pomp-rule, the pomp arm: the first Hopper study's pomp_0 keeps
    # its files).
    "learned_pendulum": Study(
        "learned_pendulum",
        "InvertedPendulum-v5",
        tuple(RunSpec("pomp-learned", seed, 15_000) for seed in (0, 1, 2)),
        compile_updates="auto",
    ),
    "hopper_learned": Study(
        "hopper_learned",
        "Hopper-v5",
        (RunSpec("pomp-learned", 0, 20_000), RunSpec("pomp-rule", 0, 20_000)),
        compile_updates="auto",
    ),
    # Issue 31, item 5 (Walker2d-v5, never run): the model-free references, which do not depend on the learner
    # that item 3 chooses for POMP and MAAC: SAC 3 seeds to 100k and CrossQ one seed to 30k with the zoo's settings
    # (its Walker2d-v4 entries), SAC seed 0 first, CrossQ (about 30x a SAC step) second. The POMP and MAAC runs
    # follow in their own study once the learner is chosen; the CSVs of both enter the task's one report.
    "walker2d_baselines": Study(
        "walker2d_baselines",
        "Walker2d-v5",
        (
            RunSpec("sac", 0, 100_000),
            RunSpec("crossq", 0, 30_000),
            RunSpec("sac", 1, 100_000),
            RunSpec("sac", 2, 100_000),
        ),
    ),
    # Issue 33, item 3: a terminating env with no written rule (POMP learns it: pomp.yml's default entry) against
    # SB3 SAC with the zoo's settings, 2 seeds each. POMP to 15k (about 3 h of one core), SAC to 100k (about 1 h):
    # the curves compare at equal steps up to 15k, and SAC's go on to show how many steps it needs for POMP's level.
    "lunar": Study(
        "lunar",
        "LunarLanderContinuous-v3",
        (
            RunSpec("sac", 0, 100_000),
            RunSpec("pomp", 0, 15_000),
            RunSpec("sac", 1, 100_000),
            RunSpec("pomp", 1, 15_000),
        ),
        compile_updates="auto",
    ),
}


#: Groups of the SB3 logger's keys that a run's training log keeps (``time/`` is wall-clock, left out).
TRAIN_LOG_GROUPS = ("train", "planner", "model", "rollout", "reliability")


class TrainLog:
    """
    An SB3 logger output (a ``KVWriter``) that keeps every dump of the numeric ``train/``, ``planner/``,
    ``model/``, ``rollout/`` and ``reliability/`` values as a row ``{"timestep": ..., key: value}`` in ``rows``
    (the run's checkpoint meta holds them, so a resumed run goes on with its log). ``planner/improvement`` is
    the D3P improvement the model claims during data collection, averaged since the previous dump.
    """

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        self.rows = rows

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        import numbers

        row: dict[str, Any] = {"timestep": int(step)}
        for key, value in sorted(key_values.items()):
            numeric = isinstance(value, numbers.Number) and not isinstance(value, bool)
            if numeric and key.split("/")[0] in TRAIN_LOG_GROUPS:
                row[key] = float(value)  # type: ignore[arg-type]
        if len(row) > 1:
            self.rows.append(row)

    def close(self) -> None:
        pass


def attach_train_log(model: Any, rows: list[dict[str, Any]]) -> None:
    """Make ``model``'s SB3 logger write into ``rows`` (and nowhere else): see :class:`TrainLog`."""
    from stable_baselines3.common.logger import KVWriter, Logger

    # SB3's Logger writes only to KVWriter instances; TrainLog itself does not subclass it so that importing
    # this module (for `status`, `launch`) imports no torch.
    writer = type("TrainLogWriter", (TrainLog, KVWriter), {})(rows)
    model.set_logger(Logger(folder=None, output_formats=[writer]))


def write_train_log(path: Path, rows: list[dict[str, Any]]) -> None:
    """The training log as a CSV (every key any row has; empty cells where a dump lacked it), atomically."""
    if rows:
        write_csv(path, rows, ["timestep", *sorted({k for row in rows for k in row} - {"timestep"})])


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_csv(path: Path, rows: list[dict[str, Any]], fieldnames: list[str] = CSV_COLUMNS) -> None:
    """Write ``rows`` as the run's CSV (atomically: the file always matches a checkpoint)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def evaluate(model: Any, eval_env: Any, n_episodes: int, eval_seed: int, planner: bool) -> tuple[float, float, float]:
    """Deterministic return of the policy alone (``planner=False``) or of POMP's full decision rule."""
    from stable_baselines3.common.evaluation import evaluate_policy

    from benchmarks.common import policy_alone
    from sb3_pomp.pomp.safety import capture_rng_state, restore_rng_state

    rng = capture_rng_state(model.action_space)
    # The planner's statistics of these decisions go to planner_eval/ (PlannedDecision), which the training
    # log (TrainLog) does not keep.
    start = time.perf_counter()
    try:
        with contextlib.nullcontext() if planner else policy_alone(model):
            eval_env.seed(eval_seed)
            mean, std = evaluate_policy(model, eval_env, n_eval_episodes=n_episodes, deterministic=True)
    finally:
        restore_rng_state(rng, model.action_space)  # evaluation never changes the training streams
    return float(mean), float(std), time.perf_counter() - start


@dataclass
class RunPaths:
    """Files of one run: its CSV under ``results``, checkpoints, snapshots and log under ``checkpoints``."""

    results: Path
    checkpoints: Path
    env_id: str
    run: RunSpec

    @property
    def stem(self) -> str:
        return f"{env_file_name(self.env_id)}_{self.run.name}"

    @property
    def csv(self) -> Path:
        # Tagged runs are not learning-study arms: their CSVs stay out of the study's report.
        prefix = self.run.tag if self.run.tag else "learning"
        return self.results / f"{prefix}_{env_file_name(self.env_id)}_{self.run.arm}_{self.run.seed}.csv"

    @property
    def train_csv(self) -> Path:
        """The run's training log (:class:`TrainLog`): the SB3 logger's values at every dump."""
        return self.results / f"trainlog_{env_file_name(self.env_id)}_{self.run.name}.csv"

    @property
    def meta(self) -> Path:
        return self.checkpoints / f"{self.stem}_resume.json"

    def at(self, timestep: int, suffix: str) -> Path:
        return self.checkpoints / f"{self.stem}_resume_{timestep}{suffix}"

    def snapshot(self, timestep: int) -> Path:
        return self.checkpoints / f"{self.stem}_{timestep}_steps.zip"

    @property
    def log(self) -> Path:
        return self.checkpoints / f"{self.stem}.log"

    @property
    def lock(self) -> Path:
        return self.checkpoints / f"{self.stem}.lock"


def read_meta(paths: RunPaths) -> dict[str, Any] | None:
    if not paths.meta.exists():
        return None
    return json.loads(paths.meta.read_text())


def _save_checkpoint(model: Any, env: Any, paths: RunPaths, meta: dict[str, Any], rng: dict[str, Any]) -> None:
    """Agent, replay buffer, RNG and env state at ``meta['timestep']``, then the meta file that points at them."""
    from sb3_pomp.envstate import capture_env_state

    t = int(meta["timestep"])
    model.save(paths.at(t, ".zip"))
    model.save_replay_buffer(paths.at(t, ".pkl"))
    if hasattr(model, "save_model_buffer"):  # POMP's model rollouts: an exact resume between refits
        model.save_model_buffer(paths.at(t, MODEL_BUFFER_SUFFIX))
    try:
        env_state = capture_env_state(env)
    except TypeError:  # no exact snapshot of this env (e.g. Box2D's): a resume starts a new episode
        env_state = None
    extra = {"rng": rng, "env": env_state}
    _atomic_write_bytes(paths.at(t, ".state.pkl"), pickle.dumps(extra))
    previous = read_meta(paths)
    _atomic_write_bytes(paths.meta, (json.dumps(meta, indent=1) + "\n").encode())
    if previous is not None and int(previous["timestep"]) != t:
        for suffix in (".zip", ".pkl", ".state.pkl", MODEL_BUFFER_SUFFIX):
            paths.at(int(previous["timestep"]), suffix).unlink(missing_ok=True)


def _load_checkpoint(paths: RunPaths, meta: dict[str, Any], env: Any, overrides: dict[str, Any] | None = None) -> Any:
    """The run's agent at its checkpoint, with its buffer, env and RNG state; ``overrides`` replace saved attributes."""
    from sb3_pomp.envstate import restore_env_state
    from sb3_pomp.pomp.safety import restore_rng_state

    t = int(meta["timestep"])
    cls = agent_class(paths.run.arm)
    model = cls.load(paths.at(t, ".zip"), env=env, device="cpu", force_reset=False, custom_objects=overrides or None)
    model.load_replay_buffer(paths.at(t, ".pkl"))
    model.buffer_size = model.replay_buffer.buffer_size  # a forked run may have an enlarged buffer
    model_buffer = paths.at(t, MODEL_BUFFER_SUFFIX)
    if model_buffer.exists():
        model.load_model_buffer(model_buffer)
    elif hasattr(model, "load_model_buffer"):
        print(
            f"note: {model_buffer.name} is missing (a packed checkpoint, or one older than the file): the model "
            "buffer is regenerated at the next training step and holds fewer refits' rollouts than an "
            "uninterrupted run's until model_buffer_retain refits have refilled it",
            flush=True,
        )
    extra = pickle.loads(paths.at(t, ".state.pkl").read_bytes())
    if extra["env"] is None:
        truncate_for_new_episode(model)
        meta.setdefault("inexact_resumes", []).append(t)
        print(
            f"note: no exact snapshot of {paths.env_id} (only MuJoCo and DeepMind Control Suite envs have one): the "
            f"run goes on from a new episode, its interrupted episode truncated at step {t}, so it is not the "
            "uninterrupted run (recorded in the checkpoint meta as 'inexact_resumes')",
            flush=True,
        )
    else:
        restore_env_state(model.get_env(), extra["env"])
    restore_rng_state(extra["rng"], model.action_space)
    return model


def truncate_for_new_episode(model: Any) -> None:
    """
    Go on from a new episode: the last stored transition of a running episode becomes a time-limit truncation (``done``
    and ``timeout``: not terminal for learning, but the episode's end, as SB3's ``truncate_last_trajectory`` makes it),
    and the next ``learn`` resets the env. A buffer without ``handle_timeout_termination`` is left as it is (a done
    would be terminal there).
    """
    buffer = model.replay_buffer
    if buffer.size() > 0 and buffer.handle_timeout_termination:
        last = (buffer.pos - 1) % buffer.buffer_size
        running = buffer.dones[last] == 0  # per env; an episode that had ended keeps its termination
        buffer.dones[last, running] = 1.0
        buffer.timeouts[last, running] = 1.0
    model._last_obs = None  # SB3's _setup_learn resets the env


#: A POMP checkpoint's model buffer (``save_model_buffer``): in the local checkpoints, not in the packs (it is
#: ``retain`` refits x ``rollout_batch_size`` x length transitions, 43 MB on Hopper at length 1).
MODEL_BUFFER_SUFFIX = ".model_buffer.pt"


def _agent_args(spec: RunSpec, env_id: str, env: Any) -> dict[str, Any]:
    return dict(arm=spec.arm, env_id=env_id, env=env, seed=spec.seed, buffer_size=spec.buffer_size)


def fork(source: RunPaths, target: RunPaths) -> None:
    """
    Start ``target`` from ``source``'s latest checkpoint, with the replay buffer enlarged to the target's
    ``buffer_size`` (a run whose buffer never wrapped samples exactly as it would have with the larger one),
    and ``source``'s policy snapshots copied along.
    """
    import shutil

    from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

    meta = read_meta(source)
    if meta is None:
        raise SystemExit(f"{source.stem} has no checkpoint to fork")
    if read_meta(target) is not None:
        raise SystemExit(f"{target.stem} exists already")
    t = int(meta["timestep"])
    target.checkpoints.mkdir(parents=True, exist_ok=True)
    target.csv.parent.mkdir(parents=True, exist_ok=True)
    buffer = load_from_pkl(source.at(t, ".pkl"))
    stored = buffer.buffer_size if buffer.full else buffer.pos
    if buffer.full and (buffer.pos != 0 or t != buffer.buffer_size * buffer.n_envs):
        raise SystemExit(f"{source.stem}'s buffer has wrapped: it cannot be enlarged exactly")
    # Exactly full (pos back at 0 after the last slot): nothing was overwritten, the data is in order.
    buffer.pos, buffer.full = stored, False
    size = target.run.buffer_size
    for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        old = getattr(buffer, key)
        new = np.zeros((size, *old.shape[1:]), dtype=old.dtype)
        new[:stored] = old[:stored]
        setattr(buffer, key, new)
    buffer.buffer_size = size
    save_to_pkl(target.at(t, ".pkl"), buffer)
    shutil.copyfile(source.at(t, ".zip"), target.at(t, ".zip"))
    shutil.copyfile(source.at(t, ".state.pkl"), target.at(t, ".state.pkl"))
    for snapshot in source.checkpoints.glob(f"{source.stem}_*_steps.zip"):
        step = int(snapshot.name[len(source.stem) + 1 :].split("_")[0])
        shutil.copyfile(snapshot, target.snapshot(step))
    meta = {**meta, "steps": target.run.steps, "forked_from": source.stem}
    _atomic_write_bytes(target.meta, (json.dumps(meta, indent=1) + "\n").encode())
    write_csv(target.csv, meta["rows"])
    print(f"forked {source.stem} at t={t} into {target.stem} (buffer {size})")


def run(
    env_id: str,
    spec: RunSpec,
    results: Path = RESULTS,
    checkpoints: Path | None = None,
    eval_freq: int = 1000,
    n_eval: int = 10,
    planner_eval_freq: int = 5000,
    n_planner_eval: int = 5,
    snapshot_freq: int = 10_000,
    make: Any = None,
    compile_updates: str = "off",
) -> Path:
    """
    Train one run to ``spec.steps`` env steps, resuming from its checkpoint when there is one.

    :param make: ``(arm, env_id, env, seed) -> agent`` (default :func:`make_agent`; tests pass small agents).
    :param compile_updates: The study's ``compile_updates`` for POMP/MAAC arms (:func:`resolve_compile_updates`);
        what each process used is recorded in the checkpoint meta (``"compile_updates"``: ``[timestep, mode]``).
    :return: The run's CSV.
    """
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_pomp
    from sb3_pomp.pomp.safety import capture_rng_state

    checkpoints = checkpoints or default_checkpoints()
    paths = RunPaths(results, checkpoints, env_id, spec)
    results.mkdir(parents=True, exist_ok=True)
    checkpoints.mkdir(parents=True, exist_ok=True)
    env_kwargs = study_env_kwargs(env_id)
    maker = study_env_maker(env_id)
    env = make_vec_env(maker, n_envs=1, seed=spec.seed, env_kwargs=env_kwargs)
    eval_env = make_vec_env(maker, n_envs=1, seed=spec.seed + 1000, env_kwargs=env_kwargs)
    meta = read_meta(paths)
    overrides: dict[str, Any] = {}
    if spec.arm in POMP_ARMS:
        mode, message = resolve_compile_updates(compile_updates)
        overrides["compile_updates"] = mode
        print(message, flush=True)
    overrides.update(dict(spec.overrides))
    if meta is not None:
        model = _load_checkpoint(paths, meta, env, overrides)
        print(f"resumed {paths.stem} at t={meta['timestep']} ({meta['train_wall_s']:.0f} s of training)", flush=True)
    else:
        if make:
            model = make(spec.arm, env_id, env, spec.seed, **overrides)
        else:
            model = make_agent(**_agent_args(spec, env_id, env), **overrides)
        meta = {"timestep": 0, "train_wall_s": 0.0, "eval_wall_s": 0.0, "rows": [], "steps": spec.steps}
        print(f"started {paths.stem}", flush=True)
    if "compile_updates" in overrides:
        meta.setdefault("compile_updates", []).append([int(meta["timestep"]), overrides["compile_updates"] or "eager"])
    if spec.overrides:
        meta.setdefault("overrides", []).append([int(meta["timestep"]), {k: repr(v) for k, v in spec.overrides}])
    print(f"code: sb3_pomp from {Path(sb3_pomp.__file__).parent}, torch threads {th.get_num_threads()}", flush=True)
    planner_arm = getattr(model.policy, "planner", None) is not None
    attach_train_log(model, meta.setdefault("train_log", []))
    while int(meta["timestep"]) < spec.steps:
        start = time.perf_counter()
        chunk = min(eval_freq, spec.steps - int(meta["timestep"]))
        follow_zoo_rate(model)  # the zoo's lin_ learning rates (LunarLanderContinuous' SAC), else nothing
        model.learn(chunk, reset_num_timesteps=False)
        # Flush what the logger averaged since its last dump, so that every window ends at a checkpoint and a
        # resumed run logs the same rows as an uninterrupted one.
        model.logger.dump(step=model.num_timesteps)
        meta["train_wall_s"] += time.perf_counter() - start
        t = int(meta["timestep"]) + chunk
        assert model.num_timesteps == t, (model.num_timesteps, t)
        meta["timestep"] = t
        rng = capture_rng_state(model.action_space)
        evals = [("policy", n_eval)]
        if planner_arm and t % planner_eval_freq == 0:
            evals.append(("planner", n_planner_eval))
        for decision, n in evals:
            mean, std, eval_s = evaluate(model, eval_env, n, 1_000_000 * (spec.seed + 1) + t, decision == "planner")
            meta["eval_wall_s"] += eval_s
            row = dict(zip(CSV_COLUMNS, [spec.arm, spec.seed, t, mean, std, round(meta["train_wall_s"], 1)]))
            meta["rows"].append({**row, "decision": decision, "eval_s": round(eval_s, 1)})
            print(f"{paths.stem} t={t} {decision}: {mean:.1f} +- {std:.1f} (eval {eval_s:.0f} s)", flush=True)
        if snapshot_freq and t % snapshot_freq == 0:
            model.save(paths.snapshot(t))
        _save_checkpoint(model, env, paths, meta, rng)
        write_csv(paths.csv, meta["rows"])
        write_train_log(paths.train_csv, meta["train_log"])
    return paths.csv


# ---------------------------------------------------------------------------------------------- lanes
def machine_file(study: Study, results: Path = RESULTS) -> Path:
    return results / f"study_{study.name}_machine.json"


def worktree_for(commit: str) -> Path:
    """A git worktree of ``commit`` beside the repository (created when missing)."""
    path = REPO.parent / f"sb3_pomp_study_{commit[:10]}"
    if not (path / "benchmarks" / "study.py").exists():
        subprocess.run(["git", "-C", str(REPO), "worktree", "prune"], check=True)
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), commit], check=True)
    return path


def _run_is_done(paths: RunPaths) -> bool:
    """Done when its checkpoint says so, or, on a machine without the checkpoints, when its tracked CSV does."""
    return _progress(paths)[1] >= paths.run.steps


def lane(study: Study, results: Path, checkpoints: Path, threads: int, only: list[str] | None = None) -> None:
    """Take up the study's unfinished runs one after the other; a run held by another lane is skipped."""
    for spec in study.runs:
        if only and spec.name not in only:
            continue
        paths = RunPaths(results, checkpoints, study.env_id, spec)
        if _run_is_done(paths):
            continue
        with paths.lock.open("a+") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue
            lock.seek(0)
            lock.truncate()
            lock.write(f"{os.getpid()}\n")
            lock.flush()
            if _run_is_done(paths):
                continue
            command = run_command(study, spec, threads, results, checkpoints)
            with paths.log.open("a") as log:
                log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(command)}\n")
                log.flush()
                code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, cwd=Path.cwd())
            if code != 0:
                print(f"{paths.stem} exited with {code}; see {paths.log}", flush=True)


def run_command(study: Study, spec: RunSpec, threads: int, results: Path, checkpoints: Path) -> list[str]:
    """
    The process a lane starts for one run: ``run --study S --run NAME``, which takes the run's whole
    :class:`RunSpec` (its ``overrides`` included) and the study's task and ``compile_updates`` from :data:`STUDIES`
    (:func:`resolve_run`), so that nothing of the spec is lost between the lane and the run.
    """
    command = [sys.executable, "-m", "benchmarks.study", "run", "--study", study.name, "--run", spec.name]
    return command + ["--threads", str(threads), "--results", str(results), "--checkpoints", str(checkpoints)]


def resolve_run(args: argparse.Namespace) -> tuple[str, RunSpec, str]:
    """
    The env id, run spec and ``compile_updates`` of a ``run`` command: the study's run named by ``--run`` (what a
    lane starts, :func:`run_command`), or a run outside any study from ``--env``, ``--arm``, ``--steps`` and the
    other flags (no overrides).

    :raises SystemExit: For an unknown run name, or a run without ``--run`` that lacks ``--env``, ``--arm`` or
        ``--steps``.
    """
    if args.run is not None:
        study = STUDIES[args.study]
        specs = {spec.name: spec for spec in study.runs}
        if args.run not in specs:
            raise SystemExit(f"study {study.name} has no run {args.run!r}; its runs: {', '.join(specs)}")
        return study.env_id, specs[args.run], study.compile_updates
    if args.env is None or args.arm is None or args.steps is None:
        raise SystemExit("run needs --study and --run (a study's run), or --env, --arm and --steps")
    return args.env, RunSpec(args.arm, args.seed, args.steps, args.tag, args.buffer_size), args.compile_updates


def packs_dir(results: Path = RESULTS) -> Path:
    """Tracked copies of unfinished runs' latest checkpoints (``pack``), so that a study survives a new machine."""
    return results / "resume"


#: The attribute a packed replay buffer keeps its next observations in (see :func:`compact_replay_buffer`).
_PACKED_NEXT = "_packed_next_observations"


def compact_replay_buffer(pickled: bytes) -> bytes:
    """
    A pickled SB3 ``ReplayBuffer`` without the copy of every observation that ``next_observations`` is: a stored
    transition's next observation is the next row's observation except where an episode ends, at the newest row
    and in the unfilled tail, so only those rows are kept (a fifth of a Hopper pack, exactly restored by
    :func:`restore_replay_buffer`). Other buffers (dict observations, SB3's ``optimize_memory_usage``) are
    returned as they are.

    :param pickled: The ``.pkl`` that ``save_replay_buffer`` wrote.
    :return: The pickled buffer to pack.
    """
    buffer = pickle.loads(pickled)
    nxt = getattr(buffer, "next_observations", None)
    obs = getattr(buffer, "observations", None)
    if not isinstance(nxt, np.ndarray) or not isinstance(obs, np.ndarray) or nxt.shape != obs.shape:
        return pickled
    rows = np.flatnonzero(~(nxt == np.roll(obs, -1, axis=0)).reshape(len(nxt), -1).all(axis=1))
    buffer.next_observations = None
    setattr(buffer, _PACKED_NEXT, (rows, nxt[rows]))
    compact = pickle.dumps(buffer, protocol=pickle.HIGHEST_PROTOCOL)
    restored = pickle.loads(restore_replay_buffer(compact)).next_observations
    assert restored.dtype == nxt.dtype and np.array_equal(restored, nxt, equal_nan=True), "buffer not restorable"
    return compact


def restore_replay_buffer(pickled: bytes) -> bytes:
    """The inverse of :func:`compact_replay_buffer` (a buffer that was not compacted is returned as it is)."""
    buffer = pickle.loads(pickled)
    if not hasattr(buffer, _PACKED_NEXT):
        return pickled
    rows, values = getattr(buffer, _PACKED_NEXT)
    delattr(buffer, _PACKED_NEXT)
    buffer.next_observations = np.roll(buffer.observations, -1, axis=0)
    buffer.next_observations[rows] = values
    return pickle.dumps(buffer, protocol=pickle.HIGHEST_PROTOCOL)


def pack(study: Study, results: Path = RESULTS, checkpoints: Path | None = None, arms: tuple = PACKED_ARMS) -> None:
    """
    Copy the latest checkpoint set of every unfinished run of ``arms`` into ``results/resume/<stem>.tar.xz``
    (commit it with the CSVs before a session ends). Finished runs' packs are deleted: their CSV is the result.
    Only the expensive arms (:data:`PACKED_ARMS`) are packed by default; a seeded SAC run is cheap to re-run and
    reproduces itself.
    """
    import tarfile

    checkpoints = checkpoints or default_checkpoints()
    packs_dir(results).mkdir(parents=True, exist_ok=True)
    for spec in study.runs:
        paths = RunPaths(results, checkpoints, study.env_id, spec)
        target = packs_dir(results) / f"{paths.stem}.tar.xz"
        meta = read_meta(paths)
        if meta is None or spec.arm not in arms:
            continue
        if int(meta["timestep"]) >= spec.steps:
            target.unlink(missing_ok=True)
            continue
        t = int(meta["timestep"])
        tmp = target.with_name(target.name + ".tmp")
        with tarfile.open(tmp, "w:xz") as archive:
            for file in (paths.meta, paths.at(t, ".zip"), paths.at(t, ".state.pkl")):
                archive.add(file, arcname=file.name)
            buffer = compact_replay_buffer(paths.at(t, ".pkl").read_bytes())
            member = tarfile.TarInfo(paths.at(t, ".pkl").name)
            member.size, member.mtime = len(buffer), int(time.time())
            archive.addfile(member, io.BytesIO(buffer))
        os.replace(tmp, target)
        print(f"packed {paths.stem} at t={t}: {target} ({target.stat().st_size / 2**20:.1f} MiB)")


def unpack(study: Study, results: Path = RESULTS, checkpoints: Path | None = None) -> None:
    """Restore packed checkpoints that are newer than (or missing from) the checkpoint folder."""
    checkpoints = checkpoints or default_checkpoints()
    checkpoints.mkdir(parents=True, exist_ok=True)
    for spec in study.runs:
        paths = RunPaths(results, checkpoints, study.env_id, spec)
        source = packs_dir(results) / f"{paths.stem}.tar.xz"
        if not source.exists():
            continue
        local = read_meta(paths)
        if local is not None and int(local["timestep"]) >= int(_packed_meta(source, paths)["timestep"]):
            continue
        t = _extract_pack(source, paths)
        print(f"unpacked {paths.stem} at t={t} from {source}")


def _packed_meta(pack_file: Path, paths: RunPaths) -> dict[str, Any]:
    import tarfile

    with tarfile.open(pack_file, "r:xz") as archive:
        return json.loads(archive.extractfile(paths.meta.name).read())  # type: ignore[union-attr]


def _extract_pack(pack_file: Path, paths: RunPaths) -> int:
    """Extract ``paths``' packed checkpoint into its checkpoint folder (the replay buffer restored); its step."""
    import tarfile

    paths.checkpoints.mkdir(parents=True, exist_ok=True)
    with tarfile.open(pack_file, "r:xz") as archive:
        archive.extractall(paths.checkpoints, filter="data")
    t = int(read_meta(paths)["timestep"])  # type: ignore[index]
    buffer = paths.at(t, ".pkl")
    buffer.write_bytes(restore_replay_buffer(buffer.read_bytes()))
    return t


def fork_from_pack(pack_file: Path, env_id: str, source: RunSpec, target: RunPaths) -> None:
    """
    :func:`fork` from a packed checkpoint of ``source`` (a run of ``env_id``), e.g. an older pack from the history:
    ``git show <commit>:benchmarks/results/resume/<stem>.tar.xz > pack.tar.xz`` (hopper_ab8_len1 forked so).
    """
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        paths = RunPaths(Path(tmp), Path(tmp) / "checkpoints", env_id, source)
        _extract_pack(pack_file, paths)
        fork(paths, target)


def unfinished_runs(
    study: Study, results: Path = RESULTS, checkpoints: Path | None = None, only: list[str] | None = None
) -> list[str]:
    """
    The names of the study's runs (of ``only``, when given) that this checkout's :func:`_run_is_done` finds
    unfinished. :func:`launch` hands the lanes this list, because the lanes run the code of the study's commit,
    whose own test may be older (before ``22a78e4``'s successors it trusted the checkpoints alone, so a
    finished run whose checkpoints were deleted would start again and overwrite its tracked CSV).
    """
    checkpoints = checkpoints or default_checkpoints()
    names = []
    for spec in study.runs:
        if only and spec.name not in only:
            continue
        if not _run_is_done(RunPaths(results, checkpoints, study.env_id, spec)):
            names.append(spec.name)
    return names


def launch(study: Study, jobs: int, threads: int, start: bool, only: list[str] | None = None) -> None:
    """Start (``start=True``: at HEAD) or resume the study's lanes in the background, ``nice``d."""
    from benchmarks.common import machine_info

    mf = machine_file(study)
    if start or not mf.exists():
        info = machine_info()
        if info["commit"].endswith("+uncommitted"):
            print("note: uncommitted changes in this checkout are not part of the study (it runs HEAD's code)")
        commit = subprocess.check_output(["git", "-C", str(REPO), "rev-parse", "HEAD"], text=True).strip()
        info.update(study=study.name, env=study.env_id, commit=commit, started=time.strftime("%Y-%m-%d %H:%M"))
        info["torch_threads"] = str(threads)
        info["runs"] = [f"{s.arm} seed {s.seed} to {s.steps}" for s in study.runs]
        if mf.exists():  # a study started again goes on on HEAD's code: keep what ran before, and where each run was
            info["history"] = continued_history(study, json.loads(mf.read_text()))
            print(f"study {study.name} goes on on {commit[:10]}; its earlier commits are in {mf.name} ('history')")
        mf.write_text(json.dumps(info, indent=2) + "\n")
    commit = json.loads(mf.read_text())["commit"]
    tree = worktree_for(commit)
    unpack(study)
    checkpoints = default_checkpoints()
    checkpoints.mkdir(parents=True, exist_ok=True)
    todo = unfinished_runs(study, RESULTS, checkpoints, only)
    if not todo:
        print(f"study {study.name}: every selected run is done (see `status`); no lane started")
        return
    first = len(lane_pid_files(study, checkpoints))
    for i in range(first, first + jobs):
        command = ["nice", "-n", "10", sys.executable, "-m", "benchmarks.study", "lane", "--study", study.name]
        command += ["--threads", str(threads), "--results", str(RESULTS), "--checkpoints", str(checkpoints)]
        command += ["--runs", ",".join(todo)]
        log = (checkpoints / f"lane_{study.name}_{i}.log").open("a")
        proc = subprocess.Popen(command, cwd=tree, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        (checkpoints / f"lane_{study.name}_{i}.pid").write_text(f"{proc.pid}\n")
        print(f"lane {i}: pid {proc.pid}, code at {tree} ({commit[:10]}), log {log.name}")


def continued_history(
    study: Study, previous: dict[str, Any], results: Path = RESULTS, checkpoints: Path | None = None
) -> list[dict[str, Any]]:
    """
    The machine file's ``history`` when ``study`` is started again on other code: the previous file's own history,
    then its commit, start and run list with the env step each run had reached (from its checkpoint, else its CSV),
    so that the results can say which steps each commit trained.
    """
    checkpoints = checkpoints or default_checkpoints()
    reached = {spec.name: _progress(RunPaths(results, checkpoints, study.env_id, spec))[1] for spec in study.runs}
    entry = {k: previous[k] for k in ("commit", "started", "runs") if k in previous}
    entry["until"] = time.strftime("%Y-%m-%d %H:%M")
    entry["steps_reached"] = reached
    return [*previous.get("history", []), entry]


def lane_pid_files(study: Study, checkpoints: Path) -> list[Path]:
    """The pid files of ``study``'s lanes, ``lane_<study>_<i>.pid`` (not those of a study whose name extends it)."""
    pattern = re.compile(rf"lane_{re.escape(study.name)}_[0-9]+\.pid")
    return sorted(p for p in checkpoints.glob("lane_*.pid") if pattern.fullmatch(p.name))


def stop(study: Study) -> None:
    """Stop the study's lanes and their runs (they resume from their last checkpoint)."""
    for pid_file in lane_pid_files(study, default_checkpoints()):
        pid = int(pid_file.read_text())
        try:
            os.killpg(pid, signal.SIGTERM)
            print(f"stopped lane pid {pid}")
        except ProcessLookupError:
            pass
        pid_file.unlink()


def _is_running(paths: RunPaths) -> bool:
    if not paths.lock.exists():
        return False
    with paths.lock.open("r") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(lock, fcntl.LOCK_UN)
    return False


def status(study: Study, results: Path = RESULTS, checkpoints: Path | None = None) -> list[dict[str, Any]]:
    """Print and return, per run: steps done, last evaluations, s of training per 1k steps, time left."""
    checkpoints = checkpoints or default_checkpoints()
    lines = []
    width = max([12] + [len(spec.name) for spec in study.runs])
    header = f"{'run':{width}s} {'state':8s} {'steps':>13s} {'policy':>8s} {'planner':>8s} {'s/1k':>7s} {'left h':>7s}"
    print(f"study {study.name} ({study.env_id})\n{header}")
    for spec in study.runs:
        paths = RunPaths(results, checkpoints, study.env_id, spec)
        rows, t = _progress(paths)
        last = {r["decision"]: float(r["mean_return"]) for r in rows}
        per_k = _seconds_per_1k(rows)
        left = (spec.steps - t) / 1000 * per_k / 3600 if per_k else float("nan")
        state = "running" if _is_running(paths) else ("done" if t >= spec.steps else ("stopped" if t else "queued"))
        info = dict(run=spec.name, state=state, timestep=t, steps=spec.steps, s_per_1k=per_k, hours_left=left)
        info.update({f"last_{k}": v for k, v in last.items()})
        lines.append(info)
        pol, pla = last.get("policy", float("nan")), last.get("planner", float("nan"))
        print(f"{spec.name:{width}s} {state:8s} {t:6d}/{spec.steps:6d} {pol:8.1f} {pla:8.1f} {per_k:7.0f} {left:7.1f}")
    return lines


def _progress(paths: RunPaths) -> tuple[list[dict[str, Any]], int]:
    """A run's evaluation rows and the env step it has reached: from its checkpoint, else (on a machine without the
    checkpoints) from its tracked CSV; no rows and step 0 for a run not started."""
    meta = read_meta(paths)
    if meta is not None:
        return meta["rows"], int(meta["timestep"])
    rows = _csv_rows(paths.csv)
    return rows, max((int(row["timestep"]) for row in rows), default=0)


def _csv_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def _seconds_per_1k(rows: list[dict[str, Any]], window: int = 5) -> float:
    """Training seconds per 1000 env steps over the last ``window`` evaluations (all-in, refits included)."""
    pts = sorted({int(r["timestep"]): float(r["wall_s"]) for r in rows}.items())
    if len(pts) < 2:
        return float("nan")
    (t0, w0), (t1, w1) = pts[max(0, len(pts) - 1 - window)], pts[-1]
    return (w1 - w0) / (t1 - t0) * 1000


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m benchmarks.study``."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = ["start", "resume", "status", "stop", "report", "run", "lane", "fork", "pack", "unpack"]
    parser.add_argument("command", choices=commands)
    parser.add_argument("--study", choices=sorted(STUDIES), default="hopper")
    parser.add_argument("--jobs", type=int, default=2, help="lanes (background processes), one per core")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--env", help="run: env id")
    parser.add_argument("--arm", choices=ARMS, help="run: arm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, help="run: env-step budget")
    parser.add_argument("--tag", default="", help="run: tag of a run outside the learning study")
    parser.add_argument("--buffer-size", type=int, default=BUFFER_SIZE, help="run: replay buffer size")
    parser.add_argument(
        "--compile-updates", choices=COMPILE_CHOICES, default="off", help="run: compile_updates of pomp/maac arms"
    )
    parser.add_argument("--from-study", help="fork: the study whose run is forked into --study's first run")
    parser.add_argument("--from-run", help="fork: that run's name, e.g. sac_0")
    parser.add_argument("--from-pack", type=Path, help="fork: from this pack of --from-run (not its checkpoints)")
    parser.add_argument("--runs", help="start/resume/lane: only these runs, e.g. 'sac_0,pomp_0' (default: all)")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--checkpoints", type=Path, default=None)
    parser.add_argument("--run", help="run: the name of one of --study's runs (e.g. mbpo_0), as a lane starts it")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    study = STUDIES[args.study]
    only = args.runs.split(",") if args.runs else None
    if args.command in ("start", "resume"):
        launch(study, args.jobs, args.threads, start=args.command == "start", only=only)
    elif args.command == "status":
        status(study, args.results, args.checkpoints)
    elif args.command == "stop":
        stop(study)
    elif args.command == "report":
        report(study, args.results, until=max(_STEPS["pomp"], _STEPS["maac"]))
    elif args.command == "pack":
        pack(study, args.results, args.checkpoints)
    elif args.command == "unpack":
        unpack(study, args.results, args.checkpoints)
    elif args.command == "fork":
        if not args.from_study or not args.from_run:
            raise SystemExit("fork needs --from-study and --from-run")
        source_study = STUDIES[args.from_study]
        (source_spec,) = [r for r in source_study.runs if r.name == args.from_run]
        checkpoints = args.checkpoints or default_checkpoints()
        targets = [r for r in study.runs if not only or r.name in only]
        if len(targets) != 1:
            raise SystemExit(f"fork into one run: name it with --runs, one of {', '.join(r.name for r in study.runs)}")
        target = RunPaths(args.results, checkpoints, study.env_id, targets[0])
        if args.from_pack:
            fork_from_pack(args.from_pack, source_study.env_id, source_spec, target)
        else:
            fork(RunPaths(args.results, checkpoints, source_study.env_id, source_spec), target)
    elif args.command == "lane":
        lane(study, args.results, args.checkpoints or default_checkpoints(), args.threads, only)
    else:
        env_id, spec, compile_updates = resolve_run(args)
        import torch as th

        th.set_num_threads(args.threads)
        run(env_id, spec, args.results, args.checkpoints, compile_updates=compile_updates)


if __name__ == "__main__":
    main()
