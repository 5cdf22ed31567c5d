"""Every learner improves a return: SAC, MBPO and PILCO on the cart that must reach x = 1.

``mbplan/Cart1D-v0``: 50 steps of 0.1 s, cost ``(x - 1)^2 + 0.1 v^2 + 0.01 u^2``, seeded
random pushes (none for PILCO, whose spec needs none). A policy that does nothing earns
about -50 (it stays near x = 0); one that drives to the target and stops there about
-15. Each test runs a learner for seconds and asks for a return a broken learner does
not reach. Each was run against one (kept nowhere) and failed: the reward SAC stores
with its sign flipped (-36 falling to -215), the reward of MBPO's model rollouts
flipped (-49 to -247), PILCO's optimiser climbing the expected cost (18.4 to 24.4).
"""

from typing import Any, ClassVar

import pytest

from mbplan.agents import MBPO, SAC, MBPOConfig, SACConfig
from mbplan.agents.pilco import PILCO, PILCOConfig
from mbplan.tasks import Cart1DTask

CART = "mbplan/Cart1D-v0"


@pytest.mark.slow
def test_sac_learns_to_drive_the_cart_to_its_target(tmp_path):
    config = SACConfig(env=CART, total_steps=1000, learning_starts=100, eval_every=250, eval_episodes=3,
                       hidden=(64, 64), seed=0, compile=False, bfloat16=False)  # fmt: skip
    returns = SAC(config, tmp_path, quiet=True).train()["eval_returns"]
    # measured: -95, -52, -34, -24 (seed 1: -58, -35, -31, -28)
    assert returns[-1] > -35.0 and returns[-1] > returns[0] + 20.0, returns


@pytest.mark.slow
def test_mbpo_learns_to_drive_the_cart_to_its_target_in_300_steps(tmp_path):
    config = MBPOConfig.for_env(CART, total_steps=300, eval_every=100, eval_episodes=3, gradient_steps=5,
                                hidden=(64, 64), seed=0, compile=False, bfloat16=False)  # fmt: skip
    returns = MBPO(config, tmp_path, quiet=True).train()["eval_returns"]
    # measured: -49, -49, -22 (seeds 1, 2 end at -28, -31); SAC alone: -95 and -58 at 250 steps
    assert returns[-1] > -35.0 and returns[-1] > returns[0] + 15.0, returns


class Cart1DForPILCO(Cart1DTask):
    """The cart without pushes, with the state PILCO propagates (x, v) and its saturating cost."""

    pilco_spec: ClassVar[dict[str, Any] | None] = dict(
        angles=[], policy_inputs=[0, 1], dyn_inputs=[0, 1], cost_inputs=[0, 1], cost_target=[1.0, 0.0],
        cost_matrix=[[1.0, 0.0], [0.0, 0.3]], cost_width=0.5, u_max=[1.0], horizon=25,
        init_mean=[0.0, 0.0], init_std=0.05, dt=0.1, labels=["x (m)", "v (m/s)"],
    )  # fmt: skip


@pytest.mark.slow
def test_pilco_learns_to_drive_the_cart_to_its_target_in_one_trial(tmp_path):
    task = Cart1DForPILCO(push=0.0)
    config = PILCOConfig(env=task.env_id, trials=1, seed=0, basis_functions=5, opt_iterations=20)
    summary = PILCO(config, tmp_path, quiet=True, task=task).train()
    random_trial, learned = summary["trial_costs"]
    # measured: 18.4 for the random trial, 9.3 for the first policy (saturating cost, 25 steps)
    assert learned < 0.6 * random_trial, summary["trial_costs"]
    # and the model's prediction of the policy's cost was close to what it got
    assert abs(summary["predicted_costs"][1] - learned) < 0.25 * learned, summary
