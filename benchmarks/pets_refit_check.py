"""Which refit settings learn a PETS run's dynamics? Fresh ensembles on its saved buffer.

Each variant trains a new ensemble (the run's sizes and preprocessing) on the run's
first ``--train`` transitions and scores the ensemble mean's one-step prediction of
each observation's change on the transitions after them (later episodes, the data a
planner meets next): R^2, the share of the change's variance explained. HalfCheetah's
forward velocity (``obs[8]``) is what its reward sums, so it is printed apart.

Variants (``TrainConfig`` fields; all start from the same seed):

- ``nll``: the defaults of a refit before this check (batch 256, patience 25, early
  stopping on the holdout Gaussian NLL);
- ``mse``: the same, stopping on the holdout MSE;
- ``nll-b32`` / ``mse-b32``: batch 32 (mbrl-lib's HalfCheetah setting);
- ``fixed100``: batch 32, no holdout, 100 epochs (the PETS paper and mbrl-lib train
  a fixed number of epochs).

Run: ``python benchmarks/pets_refit_check.py runs/bench_pets_cheetah3/seed0 --train 4000``.
The run is read without being changed (``mbplan.agents.load_trained``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import torch

from mbplan.agents import PETS, load_trained
from mbplan.models import DynamicsModel, ProbabilisticEnsemble
from mbplan.runs import RunError

VARIANTS: dict[str, dict[str, Any]] = {
    "nll": dict(stop_on="nll"),
    "mse": dict(stop_on="mse"),
    "nll-b32": dict(stop_on="nll", batch_size=32),
    "mse-b32": dict(stop_on="mse", batch_size=32),
    "fixed100": dict(batch_size=32, holdout_ratio=0.0, epochs=100),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a PETS run directory with a checkpoint")
    p.add_argument("--train", type=int, default=4000, help="transitions to train on (the first ones)")
    p.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    try:
        agent = load_trained(args.run)  # read-only: the run is not changed
    except RunError as err:
        p.error(str(err))
    if not isinstance(agent, PETS):
        p.error(f"{args.run}: not a `mbplan train pets` run")
    config = agent.config
    data, n = agent.buffer.get(), len(agent.buffer)
    if not 0 < args.train < n:
        p.error(f"--train must lie in (0, {n}): the buffer holds {n} transitions")
    obs, act, nxt = (torch.as_tensor(x, dtype=torch.float32) for x in (data.obs, data.action, data.next_obs))
    cut = args.train
    print(f"{args.run} ({config.env}): train on transitions 0-{cut - 1}, score on {cut}-{n - 1}")
    for name in args.variants:
        ensemble = ProbabilisticEnsemble(agent.task.feature_dim(agent.obs_dim) + agent.act_dim, agent.obs_dim,
                                         config.ensemble_size, config.hidden, config.depth,
                                         seed=args.seed)  # fmt: skip
        model = DynamicsModel(ensemble, agent.obs_dim, agent.act_dim, preprocess=agent.task.preprocess)
        fit = {"epochs": 300, "patience": 25, "seed": args.seed, **VARIANTS[name]}
        t0 = time.perf_counter()
        metrics = model.fit(obs[:cut], act[:cut], nxt[:cut], **fit)
        seconds = time.perf_counter() - t0
        scores = []
        for rows in (slice(cut, n), slice(0, cut)):
            with torch.no_grad():
                mean, _ = model.predict(obs[rows], act[rows])
            true = nxt[rows] - obs[rows]
            pred = mean[model.elites].mean(dim=0) - obs[rows]
            scores.append(1 - ((true - pred) ** 2).mean(dim=0) / true.var(dim=0))
        later, seen = scores
        key = 8 if config.env == "HalfCheetah-v5" else 0  # the forward velocity, or obs[0]
        print(f"{name:9s} best epoch {metrics.best_epoch:3d} of {metrics.epochs_run:3d} ({seconds:4.0f} s): "
              f"R^2 of obs[{key}] later {later[key]:.2f} (training rows {seen[key]:.2f}); "
              "every obs later: " + " ".join(f"{v:.2f}" for v in later.tolist()), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
