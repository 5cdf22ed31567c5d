"""What an MBPO checkpoint's parts are doing: the value, the model, the policy, the data.

A model-free SAC run's checkpoint gives the value and the policy figures alone, as a
control at the same env steps.

For issue 27 (why a Hopper curve falls back after reaching ~1 000), measured, not
guessed, on fresh evaluation episodes that no part was trained on:

- **value**: ``min(Q1, Q2)(s_t, a_t)`` along deterministic episodes against their
  discounted Monte Carlo return ``G_t = sum_k gamma^k r_{t+k}`` (only steps whose
  episode ended by termination, or with at least 300 steps left, so the cut-off tail is
  under ``gamma^300 = 5%``), and against ``G_t`` plus the soft value's entropy bonus
  (``-alpha log pi`` of the stochastic policy at the visited states), which SAC's critic
  also counts;
- **model**: the elites' mean prediction against the real next states, one step and
  open loop along the real actions for ``k = 1, 5, 10, 15``, as MSE in the model's
  normalised units (the holdout MSE's scale), and the task reward of predicted
  transitions against the env's;
- **policy**: its entropy estimate ``-E log pi`` at the visited states, and ``alpha``;
- **data**: the model buffer's size and share of terminal transitions, ``k``.

    python benchmarks/mbpo_diagnose.py --run runs/mbpo_hopper/checkpoint --episodes 5
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mbplan.agents import MBPO, SAC, MBPOConfig, SACConfig
from mbplan.runs import load_state


def _agent(checkpoint: Path) -> SAC:
    """The MBPO (or, for a model-free run's checkpoint, SAC) agent the checkpoint holds."""
    state = load_state(checkpoint / "state.pt")
    cfg = dict(state["config"])
    for key, value in cfg.items():
        if isinstance(value, list):
            cfg[key] = tuple(value)
    out = Path(tempfile.mkdtemp()) / "diag"
    mbpo = "rollout_schedule" in cfg
    agent = MBPO(MBPOConfig(**cfg), out, quiet=True) if mbpo else SAC(SACConfig(**cfg), out, quiet=True)
    agent._load_from(checkpoint)
    return agent


def _episodes(agent: SAC, n: int, seed: int) -> list[dict[str, np.ndarray]]:
    out = []
    for i in range(n):
        obs, _ = agent.eval_env.reset(seed=seed + i)
        rows: dict[str, list[Any]] = {k: [] for k in ("obs", "act", "rew", "next", "term")}
        done = False
        while not done:
            a = agent.learner.act(obs, deterministic=True)
            nxt, r, term, trunc, _ = agent.eval_env.step(agent.scale(a))
            for k, v in zip(rows, (obs, a, r, nxt, term), strict=True):
                rows[k].append(v)
            obs, done = nxt, term or trunc
        out.append({k: np.asarray(v, dtype=np.float32) for k, v in rows.items()})
    return out


@torch.no_grad()
def diagnose(checkpoint: Path, episodes: int = 5, seed: int = 20_000) -> dict[str, Any]:
    """The figures above for the checkpoint folder ``checkpoint``."""
    agent = _agent(checkpoint)
    learner, gamma = agent.learner, agent.config.gamma
    alpha = float(learner.log_alpha.exp())
    eps = _episodes(agent, episodes, seed)
    q_gap, q_gap_soft, q_rel, g_all, ent_all = [], [], [], [], []
    for ep in eps:
        s, a, r = (torch.as_tensor(ep[k]) for k in ("obs", "act", "rew"))
        q1, q2 = learner.critic(s, a)
        q = torch.minimum(q1, q2).numpy()
        _, logp = learner.actor(s, generator=torch.Generator().manual_seed(0))  # stochastic samples
        bonus = -alpha * logp.numpy()
        n = len(r)
        g = np.zeros(n)
        gb = np.zeros(n)
        acc = accb = 0.0
        for t in range(n - 1, -1, -1):
            acc = float(r[t]) + gamma * acc
            accb = float(r[t]) + gamma * (bonus[t + 1] if t + 1 < n else 0.0) + gamma * accb
            g[t], gb[t] = acc, accb
        ended = bool(ep["term"][-1])
        use = np.arange(n) if ended else np.arange(max(0, n - 300))
        if len(use):
            q_gap.append(q[use] - g[use])
            q_gap_soft.append(q[use] - gb[use])
            q_rel.append((q[use] - g[use]) / np.maximum(1.0, np.abs(g[use])))
            g_all.append(g[use])
        ent_all.append(-logp.numpy())
    returns = [float(ep["rew"].sum()) for ep in eps]
    gap = np.concatenate(q_gap) if q_gap else np.array([np.nan])
    gap_soft = np.concatenate(q_gap_soft) if q_gap_soft else np.array([np.nan])
    q_start = []
    for ep in eps:
        q1, q2 = learner.critic(torch.as_tensor(ep["obs"][:1]), torch.as_tensor(ep["act"][:1]))
        q_start.append(float(torch.minimum(q1, q2)[0]))
    value = dict(
        env_steps=agent.steps,
        eval_returns=returns,
        eval_lengths=[len(ep["rew"]) for ep in eps],
        alpha=alpha,
        policy_entropy=float(np.concatenate(ent_all).mean()),
        target_entropy=learner.target_entropy,
        q_minus_mc_mean=float(gap.mean()),
        q_minus_mc_soft_mean=float(gap_soft.mean()),
        q_minus_mc_relative_median=float(np.median(np.concatenate(q_rel))) if q_rel else float("nan"),
        mc_return_mean=float(np.concatenate(g_all).mean()) if g_all else float("nan"),
        q_at_start=q_start,
        mc_at_start=[float(sum(gamma**t * float(x) for t, x in enumerate(ep["rew"]))) for ep in eps],
    )
    if not isinstance(agent, MBPO):  # a model-free run: the value and the policy only
        return value
    model = agent.model
    elites = agent.ensemble.elites
    y_std = agent.ensemble.y_std
    k_err: dict[int, list[float]] = {1: [], 5: [], 10: [], 15: []}
    rew_err: list[np.ndarray] = []
    rew_task_real: list[np.ndarray] = []
    for ep in eps:
        s, a, nxt, r = (torch.as_tensor(ep[k]) for k in ("obs", "act", "next", "rew"))
        mean, _ = model.predict(s, agent.scale_t(a))
        pred = mean[elites].mean(dim=0)
        rew_err.append((-agent.task.cost(s, agent.scale_t(a), pred) - r).abs().numpy())
        rew_task_real.append((-agent.task.cost(s, agent.scale_t(a), nxt) - r).abs().numpy())
        for k in k_err:
            if len(s) <= k:
                continue
            x = s[: len(s) - k + 1].clone()
            for j in range(k):
                m, _ = model.predict(x, agent.scale_t(a[j : j + len(x)]))
                x = m[elites].mean(dim=0)
            err = (((x - nxt[k - 1 : k - 1 + len(x)]) / y_std) ** 2).mean(dim=1)
            k_err[k].append(float(err.mean()))
    data = agent.model_buffer.get() if len(agent.model_buffer) else None
    return dict(
        **value,
        model_open_loop_mse={str(k): float(np.mean(v)) if v else float("nan") for k, v in k_err.items()},
        reward_abs_error_predicted=float(np.concatenate(rew_err).mean()),
        reward_abs_error_task_on_real=float(np.concatenate(rew_task_real).mean()),
        rollout_length=agent.k,
        model_buffer=len(agent.model_buffer),
        model_buffer_terminal_share=float(data.terminated.mean()) if data is not None else float("nan"),
        model_holdout_mse=agent.holdout_mse,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, nargs="+", required=True, help="checkpoint folders")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=20_000)
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    args = p.parse_args()
    results = {}
    for path in args.run:
        results[str(path)] = r = diagnose(path, args.episodes, args.seed)
        print(json.dumps({"checkpoint": str(path), **r}))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
