"""Every agent repeats itself for a seed and differs for another: the same seed gives
the same returns and the same collected data on a rerun (same machine, same thread
count), and a different seed does not (a run that ignored its seed would pass the
first half alone)."""

import numpy as np
import pytest

from mbplan.agents import MBPO, PETS, PILCO, SAC, MBPOConfig, PETSConfig, PILCOConfig, SACConfig
from mbplan.buffer import ReplayBuffer


def _pets(seed, out):
    cfg = PETSConfig.for_env("Pendulum-v1", episodes=2, max_steps=15, population=30, iterations=2,
                             particles=4, horizon=5, ensemble_size=2, hidden=16, depth=1, epochs=5,
                             seed=seed)  # fmt: skip
    s = PETS(cfg, out, quiet=True).train()
    return s["episode_returns"], ReplayBuffer.load(out / "checkpoint" / "buffer.npz")


def _sac(seed, out):
    cfg = SACConfig(env="Pendulum-v1", total_steps=200, learning_starts=50, batch_size=16, hidden=(16,),
                    eval_every=100, eval_episodes=1, max_steps=50, seed=seed)  # fmt: skip
    s = SAC(cfg, out, quiet=True).train()
    return s["eval_returns"], ReplayBuffer.load(out / "checkpoint" / "buffer.npz")


def _mbpo(seed, out):
    cfg = MBPOConfig.for_env("Pendulum-v1", total_steps=200, learning_starts=100, batch_size=16, hidden=(16,),
                             eval_every=100, eval_episodes=1, model_train_freq=100, rollout_batch_size=100,
                             gradient_steps=1, ensemble_size=2, num_elites=1, model_hidden=16, model_depth=1,
                             model_epochs=3, max_steps=50, seed=seed)  # fmt: skip
    s = MBPO(cfg, out, quiet=True).train()
    return s["eval_returns"], ReplayBuffer.load(out / "checkpoint" / "buffer.npz")


def _pilco(seed, out):
    cfg = PILCOConfig(trials=1, horizon=8, basis_functions=4, opt_iterations=2, gp_iterations=10, seed=seed)
    agent = PILCO(cfg, out, quiet=True)
    s = agent.train()
    return s["trial_costs"], np.concatenate([np.asarray(x) for x in agent.inputs])


AGENTS = {"pets": _pets, "sac": _sac, "mbpo": _mbpo, "pilco": _pilco}


def _data(d):
    return d.get(np.arange(len(d))).obs if isinstance(d, ReplayBuffer) else d


@pytest.mark.parametrize("name", sorted(AGENTS))
def test_a_seed_repeats_and_another_seed_differs(name, tmp_path):
    run = AGENTS[name]
    (ret_a, data_a), (ret_b, data_b), (ret_c, data_c) = (
        run(0, tmp_path / "a"),
        run(0, tmp_path / "b"),
        run(1, tmp_path / "c"),
    )
    assert ret_a == ret_b and np.array_equal(_data(data_a), _data(data_b))
    assert ret_a != ret_c and not np.array_equal(_data(data_a), _data(data_c))
