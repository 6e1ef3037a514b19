"""
Behaviour check for a refactor: run the same probe with the code before and after, and compare.

    PYTHONPATH=<old tree>:<old tree>/tests python benchmarks/refactor_check.py probe --agent A.zip --out old.json
    PYTHONPATH=.:tests python benchmarks/refactor_check.py probe --agent A.zip --out new.json
    python benchmarks/refactor_check.py compare old.json new.json

The probe (seeded, one thread) records, for a trained POMP agent on Hopper-v5:

* the planner's improvement and plans on 64 Hopper states visited by the agent's policy, for D3P's default, D3P
  at the paper's settings, D3P in data-collection mode and CEM;
* the MAAC actor loss and its gradient on those states;
* a short seeded training run (the tests' tiny settings, 400 steps, D3P in the loop): the hash of every tensor
  of the policy's state dict, the model buffer's size, the number of fits and the planned actions after it.

It imports only public or long-standing names (``POMP``, ``maac_actor_loss``, ``set_planner``,
``policy.planner.plan``), so the same file runs against older code.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np


def _hopper_states(agent, n: int = 64, seed: int = 0) -> np.ndarray:
    """``n`` states of Hopper-v5 visited by the agent's deterministic policy (each kept with probability 0.3)."""
    import gymnasium as gym
    import torch as th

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
    import torch as th

    from sb3_pomp import POMP
    from sb3_pomp.pomp.losses import maac_actor_loss

    th.set_num_threads(1)
    agent = POMP.load(agent_path, device="cpu")
    obs = th.as_tensor(_hopper_states(agent))
    out: dict = {"agent": agent_path, "agent_sha256": hashlib.sha256(Path(agent_path).read_bytes()).hexdigest()}
    paper = dict(n_iterations=10, n_step_sizes=64, step_clip=0.025, max_improvement=20.0)
    cases = {
        "d3p_default_eval": ("d3p", {}, True),
        "d3p_paper_eval": ("d3p", paper, True),
        "d3p_default_collect": ("d3p", {"train_iterations": None}, False),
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
    from settings import TINY_POMP_KWARGS  # the tests' tiny settings (tests/ on PYTHONPATH)

    model = POMP("MlpPolicy", "Hopper-v5", seed=3, device="cpu", **TINY_POMP_KWARGS)
    model.learn(400)
    tensors = model.policy.state_dict().values()
    out["train"] = {
        "state_dict_sha256": hashlib.sha256(b"".join(t.detach().numpy().tobytes() for t in tensors)).hexdigest(),
        "model_buffer_size": int(model.model_buffer.size()),
        "n_model_fits": int(model._n_model_fits),
        "actions": model.predict(obs.numpy()[:8], deterministic=True)[0].flatten().tolist(),
    }
    return out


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("probe")
    run.add_argument("--agent", required=True, help="a trained POMP Hopper-v5 zip")
    run.add_argument("--out", required=True)
    cmp = sub.add_parser("compare")
    cmp.add_argument("old")
    cmp.add_argument("new")
    args = parser.parse_args()
    if args.command == "probe":
        Path(args.out).write_text(json.dumps(probe(args.agent)) + "\n")
        print(f"wrote {args.out}")
    else:
        lines = compare(json.loads(Path(args.old).read_text()), json.loads(Path(args.new).read_text()))
        print("\n".join(lines))
        sys.exit(0)


if __name__ == "__main__":
    main()
