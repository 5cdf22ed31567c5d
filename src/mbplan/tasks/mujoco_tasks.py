"""Gymnasium's MuJoCo envs as tasks: rewards and terminations in torch, twice over.

Each task gives its env's reward as a cost in two forms:

* from **observations** (:meth:`MujocoTask.cost`, :meth:`MujocoTask.terminated`), for
  models learned on observations (PETS);
* from MuJoCo's **full physics state** (:meth:`MujocoTask.physics_cost`,
  :meth:`MujocoTask.physics_terminated`), the ``mjSTATE_FULLPHYSICS`` vector
  ``(time, qpos (nq), qvel (nv), ...)``, for planning with the simulator itself
  (:class:`~mbplan.models.simulator.MujocoSimulator`).

Where the inputs determine the reward, the two equal the env's reward to float
rounding (tested). Two cases do not, and say so:

* HalfCheetah-v5 and Hopper-v5 reward the x-displacement over the step, and their
  observations omit x. The observation cost uses the trapezoid
  ``(x_dot_before + x_dot_after) / 2``; the physics cost is exact.
* Reacher-v5 rewards the fingertip's distance to the target as MuJoCo last computed
  it: during the last stage of the final RK4 sub-step, a little short of the state
  the step ends in. Its observation carries that very vector, so the observation
  cost is exact; the physics cost places the fingertip at the final joint angles,
  which agrees within 5e-3 (rewards are of order -0.1 to -2).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from mbplan.settings import TaskSettings
from mbplan.tasks.base import Signal, Task


def _angle(sin: int, cos: int) -> Any:
    return lambda o: np.arctan2(o[:, sin], o[:, cos])


#: The few quantities worth plotting of Gymnasium's envs, read from their documented
#: observation layouts (v5, ``x`` excluded as by default); mbplan's MuJoCo tasks use
#: them, and a learned task of one of these ids (no torch reward) gets them too.
SIGNALS: dict[str, tuple[Signal, ...]] = {
    "HalfCheetah-v5": (Signal("forward velocity", "m/s", 8), Signal("torso angle", "rad", 1),
                       Signal("torso height from start", "m", 0)),
    "Hopper-v5": (Signal("forward velocity", "m/s", 5), Signal("torso height", "m", 0),
                  Signal("torso angle", "rad", 1)),
    "Walker2d-v5": (Signal("forward velocity", "m/s", 8), Signal("torso height", "m", 0),
                    Signal("torso angle", "rad", 1)),
    "Ant-v5": (Signal("forward velocity", "m/s", 13), Signal("torso height", "m", 0)),
    "Humanoid-v5": (Signal("forward velocity", "m/s", 22), Signal("torso height", "m", 0)),
    "Swimmer-v5": (Signal("forward velocity", "m/s", 3), Signal("front tip angle", "rad", 0)),
    "InvertedPendulum-v5": (Signal("pole angle", "rad", 1), Signal("cart position", "m", 0)),
    "InvertedDoublePendulum-v5": (Signal("lower pole angle", "rad", of=_angle(1, 3)),
                                  Signal("upper pole angle (to the lower)", "rad", of=_angle(2, 4)),
                                  Signal("cart position", "m", 0)),
    "Reacher-v5": (Signal("fingertip to target", "m", of=lambda o: np.hypot(o[:, 8], o[:, 9])),),
    "MountainCarContinuous-v0": (Signal("position", "m", 0), Signal("velocity", "m/s", 1)),
}  # fmt: skip


class MujocoTask(Task):
    """A Gymnasium MuJoCo env with batched torch rewards.

    Subclasses set ``env_id``, ``nq``, ``nv`` and the four cost/termination methods
    that apply. Observations ``(B, obs_dim)``; physics states ``(B, nstate)``.
    """

    nq: ClassVar[int]
    nv: ClassVar[int]
    #: Leading joint positions the observation leaves out (the x of the runners); None
    #: where the observation is not ``(qpos[skip:], qvel)`` (Reacher).
    obs_qpos_skip: ClassVar[int | None] = None
    #: The env's frame skip times MuJoCo's time step, the duration of one env step.
    dt: ClassVar[float]

    def qpos(self, physics: Tensor) -> Tensor:
        """``(..., nq)`` joint positions of full physics states ``(..., nstate)``."""
        return physics[..., 1 : 1 + self.nq]

    def qvel(self, physics: Tensor) -> Tensor:
        """``(..., nv)`` joint velocities of full physics states ``(..., nstate)``."""
        return physics[..., 1 + self.nq : 1 + self.nq + self.nv]

    def observation(self, physics: Tensor) -> Tensor:
        """The env's observation ``(..., obs_dim)`` of full physics states ``(..., nstate)``.

        What a policy or a critic trained on observations needs to judge a state the
        simulator model reached (:mod:`mbplan.value`).

        Raises:
            NotImplementedError: for an env whose observation is not ``(qpos[k:], qvel)``.
        """
        if self.obs_qpos_skip is None:
            raise NotImplementedError(f"{self.env_id}: its observation is not (qpos, qvel); no observation()")
        return torch.cat([self.qpos(physics)[..., self.obs_qpos_skip :], self.qvel(physics)], dim=-1)

    def physics_cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Step cost ``(B,)`` from full physics states before and after the step."""
        raise NotImplementedError(f"{self.env_id} has no physics-state cost")

    def physics_terminated(self, next_state: Tensor) -> Tensor:
        """``(B,)`` bool from the physics state after the step; never by default."""
        return torch.zeros(next_state.shape[0], dtype=torch.bool, device=next_state.device)

    def physics_cost_to_go(self, state: Tensor) -> Tensor:
        """A heuristic terminal cost ``(B,)`` of physics states; raises if the task has none."""
        raise NotImplementedError(f"{self.env_id} has no cost-to-go heuristic")

    @property
    def has_physics_cost_to_go(self) -> bool:
        """Whether :meth:`physics_cost_to_go` is implemented."""
        return type(self).physics_cost_to_go is not MujocoTask.physics_cost_to_go


def _ctrl(action: Tensor, weight: float) -> Tensor:
    return weight * action.square().sum(dim=-1)


class HalfCheetahTask(MujocoTask):
    """Run forward: reward ``x_dot - 0.1 |u|^2`` (``HalfCheetah-v5``), no termination.

    Observation: ``qpos[1:]`` (8) then ``qvel`` (9); ``qvel[0]`` is ``obs[8]``.
    """

    env_id = "HalfCheetah-v5"
    signals = SIGNALS["HalfCheetah-v5"]
    nq, nv, dt = 9, 9, 0.05
    obs_qpos_skip = 1
    CTRL_WEIGHT = 0.1
    settings = (
        TaskSettings("pets", horizon=30, hidden=200, depth=4, stop_on="mse"),
        TaskSettings(
            "mbpo",
            total_steps=400_000,
            epoch_length=1000,
            learning_starts=5000,
            eval_every=1000,
            target_entropy=-3.0,
            rollout_schedule=(20, 100, 1, 1),
        ),
        TaskSettings(
            "plan", horizon=20, samples=200, noise_std=0.5, temperature=0.5, iterations=3, max_steps=1000
        ),
    )

    def preprocess(self, state: Tensor) -> Tensor:
        """The root's pitch ``obs[1]`` as its sine and cosine (a flip leaves it unbounded)."""
        pitch = state[..., 1:2]
        return torch.cat([state[..., :1], torch.sin(pitch), torch.cos(pitch), state[..., 2:]], dim=-1)

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Negated reward, the x-velocity taken as the trapezoid of the two observed ones."""
        x_dot = 0.5 * (state[:, 8] + next_state[:, 8])
        return _ctrl(action, self.CTRL_WEIGHT) - x_dot

    def physics_cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Negated reward, exact: ``(x' - x) / dt`` from the two states' ``qpos[0]``."""
        x_dot = (next_state[:, 1] - state[:, 1]) / self.dt
        return _ctrl(action, self.CTRL_WEIGHT) - x_dot


class HopperTask(MujocoTask):
    """Hop forward without falling (``Hopper-v5``).

    Reward ``1 + x_dot - 0.001 |u|^2`` while healthy; the episode ends when the torso
    drops below z = 0.7, tilts past 0.2 rad, or any of ``(qpos[2:], qvel)`` leaves
    (-100, 100). Observation: ``qpos[1:]`` (5) then ``clip(qvel, -10, 10)`` (6), so
    ``z = obs[0]``, ``angle = obs[1]``, and the clipped velocities cannot trip the
    state-range test (the physics termination sees the true ones).
    """

    env_id = "Hopper-v5"
    signals = SIGNALS["Hopper-v5"]
    nq, nv, dt = 6, 6, 0.008
    obs_qpos_skip = 1
    CTRL_WEIGHT = 1e-3
    settings = (
        TaskSettings("pets", horizon=30, hidden=200, depth=4, stop_on="mse"),
        TaskSettings(
            "mbpo",
            total_steps=125_000,
            epoch_length=1000,
            learning_starts=5000,
            eval_every=1000,
            target_entropy=-1.0,
            rollout_schedule=(20, 150, 1, 15),
        ),
        # BENCHMARKS.md's Hopper-v5 setting of value-guided MPC (issue 21): with MuJoCo or
        # the ensemble as the model it walks the 1 000 steps (>= 2 500) on the seeds measured.
        TaskSettings(
            "vmpc",
            total_steps=50_000,
            learning_starts=1000,
            eval_every=2500,
            value_fit="td",
            horizon=5,
            samples=128,
            iterations=2,
            proposals=0,
            explore_noise=0.1,
            explore_optimism=1.0,
        ),
        TaskSettings(
            "plan", horizon=30, samples=200, noise_std=0.5, temperature=0.5, iterations=3, max_steps=1000
        ),
    )

    @staticmethod
    def _unhealthy(z: Tensor, angle: Tensor, rest: Tensor) -> Tensor:
        ok = (z > 0.7) & (angle > -0.2) & (angle < 0.2) & ((rest > -100) & (rest < 100)).all(dim=-1)
        return ~ok

    def terminated(self, next_state: Tensor) -> Tensor:
        """Unhealthy after the step, from the observation."""
        return self._unhealthy(next_state[:, 0], next_state[:, 1], next_state[:, 1:])

    def physics_terminated(self, next_state: Tensor) -> Tensor:
        """Unhealthy after the step, from the physics state."""
        qpos, qvel = self.qpos(next_state), self.qvel(next_state)
        return self._unhealthy(qpos[:, 1], qpos[:, 2], torch.cat([qpos[:, 2:], qvel], dim=-1))

    def _cost(self, x_dot: Tensor, action: Tensor, healthy: Tensor) -> Tensor:
        return _ctrl(action, self.CTRL_WEIGHT) - x_dot - healthy.to(x_dot.dtype)

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Negated reward; the x-velocity is the trapezoid of the observed (clipped) ones."""
        x_dot = 0.5 * (state[:, 5] + next_state[:, 5])
        return self._cost(x_dot, action, ~self.terminated(next_state))

    def physics_cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Negated reward, exact."""
        x_dot = (next_state[:, 1] - state[:, 1]) / self.dt
        return self._cost(x_dot, action, ~self.physics_terminated(next_state))


class InvertedPendulumTask(MujocoTask):
    """Keep the pole within 0.2 rad of upright (``InvertedPendulum-v5``).

    Reward 1 per step while ``|qpos[1]| <= 0.2`` and the observation is finite; the
    episode ends otherwise. Observation ``(qpos, qvel)``, so both forms are exact.
    """

    env_id = "InvertedPendulum-v5"
    signals = SIGNALS["InvertedPendulum-v5"]
    nq, nv, dt = 2, 2, 0.04
    obs_qpos_skip = 0
    settings = (
        TaskSettings("pets", horizon=25, hidden=200, depth=3),
        TaskSettings(
            "mbpo",
            total_steps=5000,
            epoch_length=250,
            learning_starts=500,
            eval_every=250,
            rollout_schedule=(1, 15, 1, 1),
            float32_gradient_steps=10,  # the paper's G for it: same return, half the products
            model_patience=25,
            model_stop_on="nll",
            model_min_improvement=0.0,
            model_improvement="mean",
            model_max_holdout=None,
        ),
        TaskSettings(
            "plan", horizon=15, samples=200, noise_std=1.0, temperature=0.1, iterations=3, max_steps=1000
        ),
    )

    @staticmethod
    def _fallen(obs: Tensor) -> Tensor:
        return ~torch.isfinite(obs).all(dim=-1) | (obs[:, 1].abs() > 0.2)

    def terminated(self, next_state: Tensor) -> Tensor:
        """Pole past 0.2 rad, or a non-finite observation."""
        return self._fallen(next_state)

    def physics_terminated(self, next_state: Tensor) -> Tensor:
        """As :meth:`terminated`, on ``(qpos, qvel)`` of the physics state."""
        return self._fallen(torch.cat([self.qpos(next_state), self.qvel(next_state)], dim=-1))

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """``-1`` while upright, 0 on the step that ends the episode."""
        return -(~self.terminated(next_state)).to(next_state.dtype)

    def cost_to_go(self, state: Tensor) -> Tensor:
        """``(x / 1 m)^2 + (angle / 0.2 rad)^2``: how close to the rail and to falling.

        The survival reward is flat until the pole falls, so a short horizon cannot see
        a cart drifting into the end of its rail (at 1 m) until it is too late; this
        heuristic makes the planner prefer the centre and upright at the window's end.
        It helps (``mbplan plan --env InvertedPendulum-v5 --terminal-cost``) but does
        not cure the drift: bringing the cart back means first tilting the pole the
        other way, which takes longer than a short window shows.
        """
        return state[:, 0].square() + (state[:, 1] / 0.2).square()

    def physics_cost_to_go(self, state: Tensor) -> Tensor:
        """:meth:`cost_to_go` of the physics state's ``(qpos, qvel)``."""
        return self.cost_to_go(torch.cat([self.qpos(state), self.qvel(state)], dim=-1))

    def physics_cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """``-1`` while upright, 0 on the step that ends the episode."""
        return -(~self.physics_terminated(next_state)).to(next_state.dtype)


class ReacherTask(MujocoTask):
    """Bring the fingertip to the target (``Reacher-v5``): reward ``-|tip - target| - |u|^2``.

    Observation: ``cos q[:2]``, ``sin q[:2]``, the target ``qpos[2:4]``, ``qvel[:2]``, and
    ``tip - target`` (2) last. Links of 0.1 m and 0.11 m (to the fingertip) from the
    origin; the target sits at ``(qpos[2], qpos[3])``; both at the same height.
    """

    env_id = "Reacher-v5"
    signals = SIGNALS["Reacher-v5"]
    nq, nv, dt = 4, 4, 0.02
    CTRL_WEIGHT = 1.0
    LINK1, LINK2 = 0.1, 0.11
    settings = (
        TaskSettings("pets", horizon=25, hidden=200, depth=3),
        TaskSettings(
            "plan", horizon=15, samples=200, noise_std=0.5, temperature=0.05, iterations=3, max_steps=50
        ),
    )

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Negated reward from the observed ``tip - target`` after the step (exact)."""
        dist = torch.linalg.vector_norm(next_state[:, 8:10], dim=-1)
        return dist + _ctrl(action, self.CTRL_WEIGHT)

    def fingertip(self, qpos: Tensor) -> Tensor:
        """``(B, 2)`` fingertip position of joint angles ``qpos[:, :2]``."""
        q0, q01 = qpos[:, 0], qpos[:, 0] + qpos[:, 1]
        return torch.stack(
            [
                self.LINK1 * torch.cos(q0) + self.LINK2 * torch.cos(q01),
                self.LINK1 * torch.sin(q0) + self.LINK2 * torch.sin(q01),
            ],
            dim=-1,
        )

    def physics_cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """Negated reward with the fingertip at the step's final joint angles."""
        qpos = self.qpos(next_state)
        dist = torch.linalg.vector_norm(self.fingertip(qpos[:, :2]) - qpos[:, 2:4], dim=-1)
        return dist + _ctrl(action, self.CTRL_WEIGHT)


MUJOCO_TASKS: tuple[type[MujocoTask], ...] = (
    HalfCheetahTask,
    HopperTask,
    InvertedPendulumTask,
    ReacherTask,
)
"""The Gymnasium MuJoCo envs mbplan has a task for (each with a physics-state reward too)."""
