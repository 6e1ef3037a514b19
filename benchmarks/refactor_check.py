"""
Behaviour check for a refactor: run the same probe with the code before and after, and compare.

    PYTHONPATH=<old tree> python benchmarks/refactor_check.py probe --agent A.zip --out old.json
    PYTHONPATH=. python benchmarks/refactor_check.py probe --agent A.zip --out new.json
    python benchmarks/refactor_check.py compare old.json new.json

    PYTHONPATH=<old tree> python benchmarks/refactor_check.py train --out old_train.json   # [case ...]
    PYTHONPATH=. python benchmarks/refactor_check.py train --out new_train.json
    python benchmarks/refactor_check.py compare-train old_train.json new_train.json

The probe (seeded, one thread) records, for a trained POMP agent on Hopper-v5:

* the planner's improvement and plans on 64 Hopper states visited by the agent's policy, for D3P's default, D3P
  at the paper's settings, D3P in data-collection mode and CEM;
* the MAAC actor loss and its gradient on those states;
* a short seeded training run (the tests' tiny settings, 400 steps, D3P in the loop): the hash of every tensor
  of the policy's state dict, the model buffer's size, the number of fits and the planned actions after it.

``train`` runs six seeded training configurations (:func:`train_probes`), each saved, loaded and trained on,
and records hashes of the policy's and the optimisers' states and the actions; ``compare-train`` says, per
case, whether they are identical (issue 32's redesign was checked this way: docs/results.md).

It imports only public or long-standing names (``POMP``, ``maac_actor_loss``, ``set_planner``,
``policy.planner.plan``, ``model_buffer``, ``_n_updates``), so the same file runs against older code.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

from sb3_pomp import POMP


def _tiny_settings() -> dict:
    """``TINY_POMP_SETTINGS`` of the ``common.py`` beside this file: the older tree this check may run against
    (``PYTHONPATH``) may have no such settings in its own ``benchmarks/common.py``."""
    spec = importlib.util.spec_from_file_location("_refactor_check_common", Path(__file__).with_name("common.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return dict(module.TINY_POMP_SETTINGS)


TINY_POMP_SETTINGS = _tiny_settings()


def _hopper_states(agent, n: int = 64, seed: int = 0) -> np.ndarray:
    """``n`` states of Hopper-v5 visited by the agent's deterministic policy (each kept with probability 0.3)."""
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    states: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    while len(states) < n:
        with th.no_grad():
            action = agent.policy.actor(th.as_tensor(obs, dtype=th.float32)[None], deterministic=True)[0].numpy()
        obs, _, terminated, truncated, _ = env.step(action)
        if rng.random() < 0.3:
            states.append(obs.copy())
        if terminated or truncated:
            obs, _ = env.reset(seed=len(states))
    return np.array(states, dtype=np.float32)


def probe(agent_path: str) -> dict:
    """Run every probe (see the module docstring) and return its results as plain lists."""
    from sb3_pomp.pomp.losses import maac_actor_loss

    th.set_num_threads(1)
    agent = POMP.load(agent_path, device="cpu")
    obs = th.as_tensor(_hopper_states(agent))
    out: dict = {"agent": agent_path, "agent_sha256": hashlib.sha256(Path(agent_path).read_bytes()).hexdigest()}
    paper = dict(n_iterations=10, n_step_sizes=64, step_clip=0.025, max_improvement=20.0)
    cases = {
        "d3p_default_eval": ("d3p", {}, True),
        "d3p_paper_eval": ("d3p", paper, True),
        "d3p_default_collect": ("d3p", {"decision": {"train_iterations": None}}, False),
        "cem_eval": ("cem", {}, True),
    }
    for name, (planner, kwargs, deterministic) in cases.items():
        th.manual_seed(1)
        agent.set_planner(planner, **kwargs)
        agent.policy.set_training_mode(False)
        result = agent.policy.planner.plan(agent.policy, obs, deterministic)
        out[name] = {
            "improvement": result.diagnostics["improvement"].tolist(),
            "mean_improvement": float(result.diagnostics["improvement"].mean()),
            "actions": result.actions.flatten().tolist(),
        }
    th.manual_seed(2)
    loss, log_prob = maac_actor_loss(
        obs, agent.actor, agent.critic, agent.dynamics, agent.termination_fn, 3, 0.99, agent._ent_coef()
    )
    grads = th.autograd.grad(loss, list(agent.actor.parameters()))
    out["maac"] = {
        "loss": float(loss),
        "log_prob": log_prob.detach().tolist(),
        "grad_sha256": hashlib.sha256(b"".join(g.numpy().tobytes() for g in grads)).hexdigest(),
        "grad_sums": [float(g.double().sum()) for g in grads],
    }
    model = POMP("MlpPolicy", "Hopper-v5", seed=3, device="cpu", **TINY_POMP_SETTINGS)
    model.learn(400)
    tensors = model.policy.state_dict().values()
    out["train"] = {
        "state_dict_sha256": hashlib.sha256(b"".join(t.detach().numpy().tobytes() for t in tensors)).hexdigest(),
        "model_buffer_size": int(model.model_buffer.size()),
        "n_model_fits": _n_model_fits(model),
        "actions": model.predict(obs.numpy()[:8], deterministic=True)[0].flatten().tolist(),
    }
    return out


def sha(tensors) -> str:
    return hashlib.sha256(b"".join(t.detach().cpu().contiguous().numpy().tobytes() for t in tensors)).hexdigest()[:16]


def optim_sha(opt) -> str:
    if opt is None:
        return "none"
    state = opt.state_dict()["state"]
    return sha([v for k in sorted(state) for v in state[k].values() if isinstance(v, th.Tensor)])


def _record(model, obs: np.ndarray) -> dict:
    opts = {
        "actor": model.actor.optimizer,
        "critic": model.critic.optimizer,
        "ent": getattr(model, "ent_coef_optimizer", None),
    }
    log_ent = getattr(model, "log_ent_coef", None)
    return {
        "policy": sha(model.policy.state_dict().values()),
        **{f"opt_{k}": optim_sha(v) for k, v in opts.items()},
        "log_ent_coef": None if log_ent is None else float(log_ent.detach()),
        "model_buffer": int(model.model_buffer.size()),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "actions": model.predict(obs, deterministic=True)[0].round(6).flatten().tolist(),
    }


def _train_case(name: str, make, steps: int, more: int, obs_env: str) -> dict:
    th.manual_seed(0)
    start = time.time()
    model = make()
    obs = np.stack([gym.make(obs_env).reset(seed=i)[0] for i in range(4)]).astype(np.float32)
    model.learn(steps)
    out = {"after": _record(model, obs)}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "agent.zip"
        model.save(path)
        model.save_replay_buffer(Path(tmp) / "rb.pkl")
        env = model.get_env()
        loaded = POMP.load(path, env=env, device="cpu")
        loaded.load_replay_buffer(Path(tmp) / "rb.pkl")
        loaded.learn(more, reset_num_timesteps=False)
        out["resumed"] = _record(loaded, obs)
    out["seconds"] = round(time.time() - start, 1)
    print(name, out["seconds"], "s", file=sys.stderr)
    return out


def train_probes(names: list[str]) -> dict:
    """Seeded training runs in several configurations (eager, compiled losses, compiled whole update, fixed
    temperature with SB3's ``gradient_steps``, a learned termination rule, ``VecNormalize`` with CEM), each then
    saved, loaded and trained on: hashes of the policy and the optimiser states, and the actions after each."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    th.set_num_threads(1)
    cases = {
        "hopper_eager": (
            lambda: POMP("MlpPolicy", "Hopper-v5", seed=3, device="cpu", **TINY_POMP_SETTINGS),
            300,
            60,
            "Hopper-v5",
        ),
        "hopper_update": (
            lambda: POMP(
                "MlpPolicy", "Hopper-v5", seed=4, device="cpu", compile_updates="update", **TINY_POMP_SETTINGS
            ),
            200,
            60,
            "Hopper-v5",
        ),
        "hopper_losses": (
            lambda: POMP("MlpPolicy", "Hopper-v5", seed=5, device="cpu", compile_updates=True, **TINY_POMP_SETTINGS),
            160,
            0,
            "Hopper-v5",
        ),
        "pendulum_fixed": (
            lambda: POMP(
                "MlpPolicy",
                "Pendulum-v1",
                seed=6,
                device="cpu",
                planner=None,
                ent_coef=0.1,
                target_update_interval=2,
                actor_max_grad_norm=1.0,
                gradient_steps=3,
                train_freq=(2, "step"),
                **{k: v for k, v in TINY_POMP_SETTINGS.items() if k != "n_policy_updates"},
            ),
            260,
            60,
            "Pendulum-v1",
        ),
        "mountaincar_learned": (
            lambda: POMP("MlpPolicy", "MountainCarContinuous-v0", seed=7, device="cpu", **TINY_POMP_SETTINGS),
            260,
            60,
            "MountainCarContinuous-v0",
        ),
        "pendulum_vecnorm": (
            lambda: POMP(
                "MlpPolicy",
                VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")])),
                seed=8,
                device="cpu",
                planner="cem",
                **TINY_POMP_SETTINGS,
            ),
            260,
            60,
            "Pendulum-v1",
        ),
    }
    return {name: _train_case(name, *cases[name]) for name in (names or list(cases))}


def _n_model_fits(model) -> int:
    """Refits that improved the model, under the name of the code at hand (issue 32 moved it)."""
    pipeline = getattr(model, "model_pipeline", None)
    return int(model._n_model_fits if pipeline is None else pipeline.n_fits)


def compare(old: dict, new: dict) -> list[str]:
    """One line per probe: the largest absolute difference (or whether the hashes are equal)."""
    lines = []
    for name in ("d3p_default_eval", "d3p_paper_eval", "d3p_default_collect", "cem_eval"):
        d_imp = np.abs(np.subtract(old[name]["improvement"], new[name]["improvement"])).max()
        d_act = np.abs(np.subtract(old[name]["actions"], new[name]["actions"])).max()
        lines.append(
            f"{name}: mean improvement {old[name]['mean_improvement']:.4f} -> {new[name]['mean_improvement']:.4f}, "
            f"max |d improvement| {d_imp:.3g}, max |d action| {d_act:.3g}"
        )
    same_grad = old["maac"]["grad_sha256"] == new["maac"]["grad_sha256"]
    d_grad = np.abs(np.subtract(old["maac"]["grad_sums"], new["maac"]["grad_sums"])).max()
    lines.append(
        f"maac: loss {old['maac']['loss']:.6f} -> {new['maac']['loss']:.6f}, gradient "
        f"{'identical' if same_grad else 'different'} (max |d per-tensor sum| {d_grad:.3g})"
    )
    same = old["train"]["state_dict_sha256"] == new["train"]["state_dict_sha256"]
    d_act = np.abs(np.subtract(old["train"]["actions"], new["train"]["actions"])).max()
    lines.append(
        f"train: state dict {'identical' if same else 'DIFFERENT'}, model buffer {old['train']['model_buffer_size']}"
        f" -> {new['train']['model_buffer_size']}, fits {old['train']['n_model_fits']} -> "
        f"{new['train']['n_model_fits']}, max |d action| {d_act:.3g}"
    )
    return lines


def compare_train(old: dict, new: dict) -> list[str]:
    """One line per training case and phase: identical, or the fields that differ."""
    lines = []
    for name in new:
        for phase in ("after", "resumed"):
            before, after = old[name][phase], new[name][phase]
            differ = [key for key in before if before[key] != after.get(key)]
            lines.append(f"{name} ({phase}): " + ("identical" if not differ else f"DIFFERENT in {differ}"))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("probe")
    run.add_argument("--agent", required=True, help="a trained POMP Hopper-v5 zip")
    run.add_argument("--out", required=True)
    cmp = sub.add_parser("compare")
    cmp.add_argument("old")
    cmp.add_argument("new")
    train = sub.add_parser("train")
    train.add_argument("--out", required=True)
    train.add_argument("cases", nargs="*", help="training cases (default: all)")
    cmp_train = sub.add_parser("compare-train")
    cmp_train.add_argument("old")
    cmp_train.add_argument("new")
    args = parser.parse_args()
    if args.command == "probe":
        Path(args.out).write_text(json.dumps(probe(args.agent)) + "\n")
        print(f"wrote {args.out}")
    elif args.command == "train":
        Path(args.out).write_text(json.dumps(train_probes(args.cases), indent=1) + "\n")
        print(f"wrote {args.out}")
    elif args.command == "compare-train":
        lines = compare_train(json.loads(Path(args.old).read_text()), json.loads(Path(args.new).read_text()))
        print("\n".join(lines))
    else:
        lines = compare(json.loads(Path(args.old).read_text()), json.loads(Path(args.new).read_text()))
        print("\n".join(lines))
        sys.exit(0)


if __name__ == "__main__":
    main()
