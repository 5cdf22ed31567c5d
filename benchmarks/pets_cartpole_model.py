"""What the learned model of a PETS cart-pole run knows after k episodes, and what the planner does with it.

For each PETS run directory given (``mbplan/CartPoleSwingUp-v0``, its buffer holding
every transition in order) and each ``k`` of ``--after``, a fresh ensemble is fitted with
the run's own model settings (members, width, depth, refit epochs, patience, watched
score; or a ``--variant``'s changes to them) on the first ``k`` episodes' transitions,
``40 k`` of them, and the start of episode ``k`` (the env reset with seed ``seed + k``, as
the run had it) is planned from twice with the run's planner, ``H`` steps:

- through the TRUE dynamics, closed loop for the whole episode: the reference swing-up
  ``A*`` (the planner solves it with the true model, BENCHMARKS.md) and its states;
- through the fitted model (the run's trajectory sampling): its first plan ``A_model``.

Printed per ``(run, k)``: the model's predicted cost of ``A*``'s first ``H`` actions and
of ``A_model``, against each one's true cost. ``J_model(A*) < J_model(A_model)`` means the
model knows a better sequence than the planner found (a search failure);
``J_model(A*) >= J_model(A_model)`` with ``J_true(A*) < J_true(A_model)`` means the model
ranks the swing-up below what it plans (a model failure: it has not learned the swing);
``J_true(A_model) >> J_model(A_model)`` is the planner exploiting a model error. Also the
model's open-loop error along ``A*``: the pole tip's predicted position (the particles'
mean) against the true one after 5, 10 and 20 steps, in metres.

Run: ``OMP_NUM_THREADS=1 python benchmarks/pets_cartpole_model.py runs/pets_cp_cem200/seed0 ...
[--after 1 2 3 5 7 9] [--variant default hidden64 ...] [--json out.json]``. The run
directories are read, never written.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mbplan import MPC
from mbplan.buffer import ReplayBuffer
from mbplan.models.ensemble import ensemble_dynamics
from mbplan.planners import make_planner
from mbplan.rollout import RolloutCost, TrajectorySampler
from mbplan.tasks import make_task

ENV = "mbplan/CartPoleSwingUp-v0"
EPISODE = 40
#: name -> changes to the run's model and refit settings.
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "mse": dict(stop_on="mse"),
    "hidden64": dict(hidden=64),
    "members10": dict(ensemble_size=10),
    "depth2": dict(depth=2),
    "wd1e-3": dict(weight_decay=1e-3),
    "no_bootstrap": dict(bootstrap=False),
    # the PETS paper and mbrl-lib keep no holdout on the cart-pole: a fixed number of epochs
    "no_holdout_300": dict(holdout_ratio=0.0, epochs=300, patience=10**6),
    "no_holdout_1000": dict(holdout_ratio=0.0, epochs=1000, patience=10**6),
}


def tip(state: torch.Tensor, length: float) -> torch.Tensor:
    """The pole tip's ``(x, y)`` for states ``(..., 4)``."""
    th = state[..., 2]
    return torch.stack([state[..., 0] + length * torch.sin(th), -length * torch.cos(th)], -1)


def one(run: Path, data: Any, config: dict[str, Any], k: int, variant: dict[str, Any]) -> dict[str, Any]:
    """Fit on ``k`` episodes of ``run``'s transitions ``data``, plan from episode ``k``'s start."""
    cfg = {**config, **variant}
    seed = int(config["seed"])
    task = make_task(ENV)
    env = task.make_env()
    n = EPISODE * k
    if len(data.obs) < n:
        raise SystemExit(f"{run} holds {len(data.obs)} transitions, fewer than {k} episodes of {EPISODE}")
    _, model = ensemble_dynamics(
        task, 4, 1, members=cfg["ensemble_size"], hidden=cfg["hidden"], depth=cfg["depth"], seed=seed,
        device="cpu",
    )  # fmt: skip
    t0 = time.perf_counter()
    fit_kw = {key: cfg[key] for key in ("weight_decay", "bootstrap", "holdout_ratio", "lr") if key in cfg}
    metrics = model.fit(
        data.obs[:n], data.action[:n], data.next_obs[:n],
        epochs=cfg["epochs"], patience=cfg["patience"], stop_on=cfg["stop_on"], seed=seed + k, **fit_kw,
    )  # fmt: skip
    fit_s = time.perf_counter() - t0
    horizon = int(cfg["horizon"])

    def planner() -> Any:
        return make_planner(
            cfg["planner"], env.action_space, samples=cfg["population"], iterations=cfg["iterations"],
            elite_fraction=cfg["elite_fraction"], seed=seed + k,
        )  # fmt: skip

    # the reference: the planner through the true dynamics, closed loop, from episode k's start
    obs, _ = env.reset(seed=seed + k)
    x0 = torch.as_tensor(obs, dtype=torch.float32)
    mpc = MPC.for_model(task.dynamics, task.cost, planner(), horizon)
    states, actions, costs = [obs], [], []
    for _ in range(EPISODE):
        a = mpc.act(obs)
        obs, reward, *_ = env.step(a)
        states.append(obs)
        actions.append(np.asarray(a, dtype=np.float32))
        costs.append(-float(reward))
    ref_actions = torch.as_tensor(np.array(actions))
    ref_states = torch.as_tensor(np.array(states), dtype=torch.float32)
    ref_solved = bool(np.mean(costs[-10:]) < 0.1)

    sampler = TrajectorySampler(
        model, task.cost, num_particles=cfg["particles"], propagation=cfg["propagation"], seed=seed + k
    )
    true_cost = RolloutCost(task.dynamics, task.cost)
    plan = planner().plan(sampler.objective(x0), horizon=horizon)
    a_model = plan.actions.reshape(1, horizon, -1).to(torch.float32)
    a_ref = ref_actions[:horizon].reshape(1, horizon, -1)
    both = torch.cat([a_ref, a_model])
    j_model = sampler(x0, both)
    j_true = true_cost(x0, both)
    # open-loop error of the particles' mean tip along the reference, TS-inf particles
    with torch.no_grad():
        x = x0.reshape(1, 4).expand(cfg["ensemble_size"], 4).contiguous()
        errors = {}
        for t in range(20):
            u = ref_actions[t].reshape(1, 1, 1).expand(x.shape[0], 1, 1)
            mean, var = model.predict(x.unsqueeze(1), u)
            x = (mean + var.sqrt() * torch.randn_like(mean)).squeeze(1)
            if t + 1 in (5, 10, 20):
                err = tip(x, task.LENGTH).mean(0) - tip(ref_states[t + 1], task.LENGTH)
                errors[t + 1] = float(err.norm())
    return dict(
        k=k, transitions=n, fit_s=fit_s, best_epoch=int(metrics.best_epoch), ref_return=-float(np.sum(costs)),
        ref_solved=ref_solved, j_model_ref=float(j_model[0]), j_model_plan=float(j_model[1]),
        j_true_ref=float(j_true[0]), j_true_plan=float(j_true[1]), tip_error=errors,
    )  # fmt: skip


def verdict(r: dict[str, Any]) -> str:
    if r["j_model_ref"] < r["j_model_plan"]:
        return "search"  # the model knows a better sequence than the planner found
    if r["j_true_ref"] < r["j_true_plan"]:
        return "model"  # the model ranks the swing-up below its own plan
    return "fine"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="PETS cart-pole run directories (read only)")
    p.add_argument("--after", type=int, nargs="+", default=[1, 2, 3, 5, 7, 9], help="episodes of data")
    p.add_argument("--variant", nargs="+", choices=sorted(VARIANTS), default=["default"])
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    out: list[dict[str, Any]] = []
    print(
        "| run | variant | k | best epoch | J_model(A*) | J_model(A_model) | J_true(A*) | J_true(A_model) "
        "| tip error 5 / 10 / 20 steps (m) | verdict |\n|---|---|---:|---:|---:|---:|---:|---:|---|---|"
    )
    for run in args.runs:
        config = json.loads((run / "config.json").read_text())
        if config["env"] != ENV:
            p.error(f"{run} is a {config['env']} run, not {ENV}")
        data = ReplayBuffer.load(run / "checkpoint" / "buffer.npz").get()  # every transition, in order
        for name in args.variant:
            for k in args.after:
                torch.manual_seed(int(config["seed"]) + k)
                r = {"run": str(run), "variant": name, **one(run, data, config, k, VARIANTS[name])}
                out.append(r)
                e = r["tip_error"]
                print(
                    f"| {run.name} | {name} | {k} | {r['best_epoch']} | {r['j_model_ref']:.1f} | "
                    f"{r['j_model_plan']:.1f} | {r['j_true_ref']:.1f} | {r['j_true_plan']:.1f} | "
                    f"{e[5]:.2f} / {e[10]:.2f} / {e[20]:.2f} | {verdict(r)} |",
                    flush=True,
                )
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
