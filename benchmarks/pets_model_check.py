"""How good is a PETS run's HalfCheetah model? Two checks on its last checkpoint.

1. One-step accuracy on transitions the saved model has not seen (the newest
   episode, played after its refit): the share of variance of each observation's
   change that the ensemble mean explains (R^2).
2. Plans against the truth: from states drawn out of the buffer, the planner plans
   through the learned model; each returned plan is then replayed in the real
   simulator from the same state (HalfCheetah's dynamics do not depend on the
   unobserved x, so ``qpos = (0, obs[:8])``, ``qvel = obs[8:]`` is the state), and
   the model's predicted return is set beside the true one.

Run: ``python benchmarks/pets_model_check.py runs/bench_pets_cheetah3/seed0 [--states 8]``.
The run is read without being changed (``mbplan.agents.load_trained``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from mbplan.agents import PETS, load_trained
from mbplan.runs import RunError


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a HalfCheetah-v5 PETS run directory with a checkpoint")
    p.add_argument("--states", type=int, default=8, help="start states for the plan check")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    try:
        agent = load_trained(args.run)
    except RunError as err:
        p.error(str(err))
    if not isinstance(agent, PETS):
        p.error(f"{args.run}: not a `mbplan train pets` run")
    if agent.config.env != "HalfCheetah-v5":
        p.error(f"{args.run} is a {agent.config.env} run; this check reconstructs HalfCheetah states")
    torch.manual_seed(args.seed)
    data = agent.buffer.get()
    n = len(agent.buffer)
    spec = agent.env.spec
    episode = int(agent.config.max_steps or (spec.max_episode_steps if spec else 0) or 1000)
    print(f"{args.run}: {agent.episodes_done} episodes, {n} transitions")

    # unseen by the saved model: an interrupted episode's transitions (its refit came
    # first), else the last whole episode (played after the last refit)
    done = agent.episodes_done * episode
    last = slice(done, n) if n - done >= 20 else slice(n - episode, n)
    obs, act, nxt = (
        torch.as_tensor(x[last], dtype=torch.float32) for x in (data.obs, data.action, data.next_obs)
    )
    with torch.no_grad():
        mean, _ = agent.model.predict(obs, act)  # (E, B, nx) next states, every member every row
    true_delta, pred_delta = nxt - obs, mean.mean(dim=0) - obs
    r2 = 1 - ((true_delta - pred_delta) ** 2).mean(dim=0) / true_delta.var(dim=0)
    print(f"one-step R^2 of the change, {last.stop - last.start} unseen transitions: positions (obs 0-7) "
          + " ".join(f"{v:.2f}" for v in r2[:8].tolist()))  # fmt: skip
    print("    velocities (obs 8-16) "
          + " ".join(f"{v:.2f}" for v in r2[8:].tolist()))  # fmt: skip

    env = gym.make("HalfCheetah-v5").unwrapped
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    start = min(n - 1, agent.config.seed_episodes * episode)
    picks = rng.choice(np.arange(start, n), size=min(args.states, n - start), replace=False)
    predicted, true = [], []
    for i in picks:
        o = data.obs[i]
        agent.mpc.reset()
        agent.mpc.act(o)
        result = agent.mpc.last_result
        assert result is not None
        env.set_state(np.concatenate([[0.0], o[:8]]), o[8:])
        plan = result.actions.detach().cpu().numpy().astype(np.float64)
        true.append(sum(float(env.step(a)[1]) for a in plan))
        predicted.append(-float(result.cost))
        print(f"  state {i}: the model promised {predicted[-1]:7.1f}, the simulator gave {true[-1]:7.1f}")
    h = agent.config.horizon
    print(f"{len(picks)} plans of {h} steps, means: model {np.mean(predicted):.1f}, true {np.mean(true):.1f}")


if __name__ == "__main__":
    main()
