"""Value-guided MPC (TD-MPC / LOOP): plan a short horizon, bootstrap it with a learned critic.

The agent acts with MPC in the real env, over either the MuJoCo simulator itself
(``model="simulator"``, as POLO plans with a true model) or a probabilistic ensemble it
refits from its own data (``model="ensemble"``, as LOOP does). Each plan scores
``H``-step sequences by their discounted cost plus the terminal cost
``-V(x_H) = -min(Q1, Q2)(o_H, pi(o_H))`` of SAC's critics (:class:`~mbplan.value.CriticValue`,
discount = SAC's ``gamma``), and the planner's own samples compete with ``proposals``
sequences of SAC's policy rolled through the same model
(:func:`~mbplan.value.policy_proposals`). Every transition MPC collects trains the critic
and the policy off-policy, SAC's updates unchanged (:class:`~mbplan.agents.sac.SAC`, whose
loop, checkpoints and resume this agent inherits).

With ``value_fit="td"`` the terminal value is instead a state-value ensemble fitted by
``n``-step TD on the same transitions (:class:`~mbplan.value.TDValue`): the value of the
controller that collected them, with no policy inside it, so the planner cannot seek
actions the critic never saw taken (the failure SAC's critic showed on Hopper); the
members' spread is its pessimism.

Evaluations play the MPC controller (its planner reseeded per evaluation) and, beside
it, the policy alone; each row of ``progress.csv`` also says how much of the plans came
from the policy's proposals and how the critic's value of the visited states compares
with the discounted return that followed them (whether the value can be trusted).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mbplan.agents.evaluation import Episode, VectorEpisode, episode_returns, play_episode, play_vector
from mbplan.agents.sac.agent import SAC
from mbplan.agents.sac.config import SACConfig
from mbplan.models import ProbabilisticEnsemble
from mbplan.models.ensemble import ensemble_dynamics
from mbplan.models.simulator import MujocoSimulator
from mbplan.mpc import MPC, BatchMPC
from mbplan.planners import PLANNERS, make_planner
from mbplan.rollout import Rollout, SequenceRolloutCost, TrajectorySampler
from mbplan.settings import SettingError, check_settings, setting
from mbplan.tasks import MujocoTask, Task, agent_settings, make_task
from mbplan.types import STATE_SEED_STRIDE
from mbplan.value import CriticValue, PolicyProposals, TDValue, policy_proposals, simulator_step
from mbplan.video import recording_env

MODELS = ("simulator", "ensemble")
VALUE_FITS = ("critic", "td")


@dataclass
class ValueMPCConfig(SACConfig):
    """Every setting of a value-guided MPC run: SAC's, then the planner's and the model's.

    Attributes:
        eval_num_envs: play each evaluation's MPC episodes this many at a time over
            Gymnasium's vector envs, every env's state planned in one call per step, each
            episode's controller seeded by its number (None: one at a time, one controller
            carried from episode to episode).
        model: plan through MuJoCo itself (simulator) or a probabilistic ensemble refitted
            from the run's data (ensemble).
        planner: a planner of the registry (mbplan.planners.PLANNERS).
        horizon: H steps planned ahead before the critic's value takes over.
        samples: N sequences per planner iteration.
        iterations: refits per plan (the planner's own default when None).
        noise_std: CEM's initial and MPPI's noise std (a quarter of the range when None).
        temperature: MPPI's lambda.
        proposals: M sequences of the policy rolled through the model, scored beside the
            planner's samples in every plan (0: none).
        value: bootstrap the horizon with a learned value as V(x_H) (off: plain MPC).
        value_fit: where V comes from: SAC's critics, V(x) = Q(o, pi(o)) (critic), or a
            state-value ensemble fitted by n-step TD on the collected transitions, the
            controller's own value with no policy in it (td).
        value_members: members of the td value ensemble.
        value_hidden: width of the td value members' two hidden layers.
        value_steps: n of the td value's n-step targets (summed within an episode).
        pessimism: k in V = mean - k std over the critics (1 with two: their minimum) or
            over the td value's members.
        explore_noise: std of the Gaussian noise added to MPC's action in training, in
            SAC's [-1, 1] units, as TD-MPC explores (0: the plan's action; evaluations
            never add it).
        explore_optimism: c > 0 makes the training MPC plan with the optimistic value
            V = mean + c std over the same members, as POLO explores with its value
            ensemble: it seeks the states the members disagree about (0: the pessimistic
            value, as evaluations always use).
        threads: the simulator's rollout threads (torch's thread count when None).
        model_every: env steps between ensemble refits (model ensemble).
        ensemble_size: members of the ensemble (model ensemble).
        model_hidden: width of the members' hidden layers.
        model_depth: hidden layers of each member.
        model_epochs: the most epochs per refit (holdout early stopping ends most sooner).
        model_patience: early-stopping patience (epochs).
        particles: trajectory-sampling particles per sequence (model ensemble).
    """

    env: str = setting("InvertedPendulum-v5", task=False)
    eval_episodes: int = setting(1, low=1)
    eval_num_envs: int | None = setting(None, low=1)
    model: str = setting("simulator", choices=MODELS)
    planner: str = setting("cem", choices=lambda: sorted(PLANNERS))
    horizon: int = setting(10, low=1)
    samples: int = setting(256, low=2)
    iterations: int | None = setting(3, low=1)
    noise_std: float | None = setting(None, low=0.0, low_open=True)
    temperature: float = setting(1.0, low=0.0, low_open=True)
    proposals: int = setting(16, low=0)
    value: bool = True
    value_fit: str = setting("critic", choices=VALUE_FITS)
    value_members: int = setting(5, low=1)
    value_hidden: int = setting(256, low=1)
    value_steps: int = setting(10, low=1)
    pessimism: float = setting(1.0, low=0.0)
    explore_noise: float = setting(0.0, low=0.0)
    explore_optimism: float = setting(0.0, low=0.0)
    threads: int | None = setting(None, low=1)
    model_every: int = setting(250, low=1)
    ensemble_size: int = setting(5, low=1)
    model_hidden: int = setting(200, low=1)
    model_depth: int = setting(3, low=1)
    model_epochs: int = setting(50, low=1)
    model_patience: int = setting(5, low=1)
    particles: int = setting(5, low=1)

    def __post_init__(self) -> None:
        check_settings(self)
        if self.gradients == "autograd" and (self.compile or self.bfloat16):
            raise SettingError(
                "gradients autograd runs without compile and bfloat16; drop them or use manual"
            )

    @classmethod
    def for_env(cls, env: str | Task, **overrides: Any) -> ValueMPCConfig:
        """The task's settings for ``"vmpc"`` (``Task.settings``), then ``overrides`` (None ignored).

        Hopper-v5's are the setting measured in BENCHMARKS.md (the TD value, H = 5,
        CEM 128 x 2, exploration noise 0.1 and optimism 1); a task without any gets the
        dataclass's defaults (InvertedPendulum-v5's measured setting).

        Args:
            env: a task, or the id (or ``module:attr``) of one.

        Raises:
            ValueError: an env mbplan has no task for (the message names the known ones).
        """
        env_id, values = agent_settings(env, "vmpc", overrides, learned_reward=False)
        return cls(env=env_id, **values)


class ValueMPC(SAC, name="vmpc", config=ValueMPCConfig):
    """Value-guided MPC writing to a run directory (see the module docstring).

    Args:
        config: the run's settings.
        out: run directory.
        quiet: no per-evaluation lines.
        task: the task (made from ``config.env`` when None); it must have a torch cost,
            and for ``model="simulator"`` be a MuJoCo task whose observation can be read
            from a physics state (HalfCheetah, Hopper, InvertedPendulum).

    Raises:
        SettingError: a model the task cannot give.
    """

    help = "value-guided MPC: short-horizon planning bootstrapped by SAC's critic, with policy proposals"

    @classmethod
    def report(cls, summary: dict[str, Any]) -> str:
        ret, speed = summary["final_return"], summary["s_per_env_step"]
        return f"final MPC evaluation return {ret:.1f}, {speed:.3f} s/env step"

    #: Settings added after checkpoints were written, with the value their code had.
    LEGACY_SETTINGS = {
        **SAC.LEGACY_SETTINGS,
        "value_fit": "critic",
        "value_members": 5,
        "value_hidden": 256,
        "value_steps": 10,
        "explore_noise": 0.0,
        "explore_optimism": 0.0,
        "eval_num_envs": None,
    }
    plays_vector_envs = True

    def __init__(
        self, config: ValueMPCConfig, out: str | Path, quiet: bool = False, task: Task | None = None
    ) -> None:
        task = make_task(config.env) if task is None else task
        if config.model == "simulator":
            if not isinstance(task, MujocoTask):
                raise SettingError(f"model simulator needs a MuJoCo task, got {config.env}")
            if task.obs_qpos_skip is None:
                raise SettingError(
                    f"{config.env}: the critic reads observations, and this env's cannot be read from a "
                    "physics state; use model ensemble"
                )
        task.check(task.make_env())
        super().__init__(config, out, quiet, task=task)
        self.task: Task = task
        assert isinstance(self.config, ValueMPCConfig)
        config = self.config  # with compile and bfloat16 settled
        self.config: ValueMPCConfig = config
        self.planner = self.make_planner(config.seed + 101)
        if config.eval_num_envs is not None and not self.planner.plans_batches():
            raise SettingError(
                f"eval_num_envs: planner {config.planner} plans one state at a time; many envs at once "
                "take a planner with a _search (mbplan.planners.batch_planners())"
            )
        self.proposal_gen = torch.Generator(device=config.device).manual_seed(config.seed + 202)
        self.td: TDValue | None = None
        if config.value_fit == "td":
            self.td = TDValue(
                self.obs_dim, gamma=config.gamma, members=config.value_members, hidden=config.value_hidden,
                learning_rate=config.learning_rate, tau=config.tau, pessimism=config.pessimism,
                seed=config.seed + 404, device=config.device,
            )  # fmt: skip
        self.sim: MujocoSimulator | None = None
        self.ensemble: ProbabilisticEnsemble | None = None
        self.model_fits = 0
        self.holdout_mse = math.nan
        if config.model == "simulator":
            self.sim = MujocoSimulator(self.env, nthread=config.threads)
            self.eval_sim = MujocoSimulator(self.eval_env, nthread=config.threads)
        else:
            self.ensemble, self.dyn = ensemble_dynamics(
                self.task, self.obs_dim, self.act_dim, members=config.ensemble_size,
                hidden=config.model_hidden, depth=config.model_depth, seed=config.seed, device=config.device,
            )  # fmt: skip
        self.mpc = self._make_mpc(
            self.planner, self.sim, self.proposal_gen, config.seed + 303, optimism=config.explore_optimism
        )
        self._shares: list[float] = []
        self._eval_plan_ms: list[float] = []  # the last evaluation's plans (progress.csv's median)

    # ------------------------------------------------------------------ parts
    def make_planner(self, seed: int) -> Any:
        """A planner of the run's settings (``planner``, ``samples``, ``iterations``,
        ``noise_std``, ``temperature``) over the env's actions, seeded with ``seed``."""
        cfg = self.config
        return make_planner(
            cfg.planner, self.env.action_space, samples=cfg.samples, iterations=cfg.iterations,
            noise_std=cfg.noise_std, temperature=cfg.temperature, seed=seed, device=cfg.device,
        )  # fmt: skip

    def evaluation_mpc(self, seed: int, optimism: float = 0.0) -> MPC:
        """A fresh MPC controller of the run's settings over its evaluation model (the
        evaluation env's simulator, or the learned ensemble), its planner, proposals and
        sampler seeded with ``seed``; the value optimistic by ``optimism`` where above 0."""
        gen = torch.Generator(device=self.config.device).manual_seed(seed)
        sim = self.eval_sim if self.sim is not None else None
        return self._make_mpc(self.make_planner(seed), sim, gen, seed, optimism=optimism)

    def play_mpc(self, mpc: MPC, start: int, frames: list[np.ndarray] | None = None) -> Episode:
        """One episode of ``mpc`` on the evaluation env from its reset with seed ``start``
        (``frames``: its renders appended, as :func:`~mbplan.agents.evaluation.play_episode`)."""
        state = self.eval_sim.get_state if self.sim is not None else None  # the ensemble plans from obs
        return play_episode(self.eval_env, mpc.act, start, on_reset=mpc.reset, state=state, frames=frames)

    def play_episodes(
        self, episodes: int, seed: int | None = None, num_envs: int | None = None
    ) -> Iterator[Episode]:
        """``episodes`` episodes of the value-guided MPC controller as it stands, each played
        as the iterator is advanced; nothing is stored or written.

        Episode ``i`` starts from the env's reset with seed ``seed + i`` (the run's
        evaluation starts by default) under a fresh controller (:meth:`evaluation_mpc`)
        seeded with the run's seed + 90 000 + ``i``, as ``benchmarks/vmpc_play.py`` plays.
        With ``num_envs`` B they are played B at a time over Gymnasium's vector envs, every
        env's state planned in one call per step (:class:`~mbplan.mpc.BatchMPC`), each
        episode's controller seeded as its fresh one: the same episodes, up to the last
        bits a batch's arithmetic can round otherwise.

        Raises:
            ValueError: a planner that plans one state at a time, with ``num_envs``.
        """
        start = self.eval_seed if seed is None else seed
        base = self.config.seed + 90_000
        if num_envs is None:
            seeds = [base + i for i in range(episodes)]
            return (self.play_mpc(self.evaluation_mpc(s), start + i) for i, s in enumerate(seeds))
        mpc = self.evaluation_batch_mpc(base, seed_offsets=(0, 0))
        played = play_vector(
            self.make_eval_env, mpc, episodes, start, num_envs, seed_of=lambda i: base + i,
            states_of=self._vector_states(),
        )  # fmt: skip
        return (p.episode for p in played)

    def evaluation_batch_mpc(
        self, seed: int, optimism: float = 0.0, seed_offsets: tuple[int, int] = (0, 0)
    ) -> BatchMPC:
        """:meth:`evaluation_mpc` for many envs at once: a :class:`~mbplan.mpc.BatchMPC` over
        the same model, value and proposals, its first system's planner, proposals and
        sampler seeded with ``seed`` (``seed_offsets``: its ``reseed``'s, see there)."""
        gen = torch.Generator(device=self.config.device).manual_seed(seed)
        sim = self.eval_sim if self.sim is not None else None
        rollout, proposals = self._mpc_parts(sim, gen, seed, optimism=optimism)
        planner = self.make_planner(seed)
        return BatchMPC(rollout, planner, self.config.horizon, proposals=proposals, seed_offsets=seed_offsets)

    def _vector_states(self) -> Any:
        """What a batch plans from in a vector env: each env's physics state (the
        simulator model), or the observations (None)."""
        if self.sim is None:
            return None
        sim = self.eval_sim
        return lambda venv: sim.get_states(venv.envs)

    def _make_mpc(
        self,
        planner: Any,
        sim: MujocoSimulator | None,
        gen: torch.Generator,
        sampler_seed: int,
        optimism: float = 0.0,
    ) -> MPC:
        """MPC over the run's model with the learned value as its terminal cost: the
        pessimistic value, or with ``optimism > 0`` the optimistic ``mean + optimism std``."""
        rollout, proposals = self._mpc_parts(sim, gen, sampler_seed, optimism=optimism)
        return MPC(rollout, planner, self.config.horizon, proposals=proposals)

    def _mpc_parts(
        self, sim: MujocoSimulator | None, gen: torch.Generator, sampler_seed: int, optimism: float = 0.0
    ) -> tuple[Rollout, PolicyProposals | None]:
        """:meth:`_make_mpc`'s rollout (the model with the value) and policy proposals."""
        cfg, task = self.config, self.task
        lo, hi = self.env.action_space.low, self.env.action_space.high  # type: ignore[attr-defined]
        rollout: Rollout
        if sim is not None:
            assert isinstance(task, MujocoTask)
            observe = task.observation
            value = self._value(observe, optimism)
            rollout = SequenceRolloutCost(
                sim,
                task.physics_cost,
                terminal_cost=value if cfg.value else None,
                terminated=task.physics_terminated if task.can_terminate else None,
                discount=cfg.gamma,
            )
            step = simulator_step(sim)
        else:
            observe = None
            value = self._value(None, optimism)
            rollout = TrajectorySampler(
                self.dyn,
                task.cost,
                num_particles=cfg.particles,
                terminal_cost=value if cfg.value else None,
                terminated=task.terminated if task.can_terminate else None,
                seed=sampler_seed,
                discount=cfg.gamma,
                cost_blocks=task.cost_blocks,
            )
            step = self.dyn
        proposals = None
        if cfg.proposals > 0:
            proposals = policy_proposals(
                self.learner.actor, step, num=cfg.proposals, low=lo, high=hi, observe=observe, generator=gen
            )
        return rollout, proposals

    def _value(self, observe: Any, optimism: float = 0.0) -> CriticValue | TDValue:
        """The learned ``V`` (its terminal cost ``-V``) reading model states through
        ``observe``: pessimistic, or optimistic where ``optimism > 0``."""
        value: CriticValue | TDValue
        if self.td is not None:
            value = self.td.with_observe(observe)
        else:
            value = CriticValue.from_learner(self.learner, observe=observe, pessimism=self.config.pessimism)
        return value.optimistic(optimism) if optimism > 0 else value

    def _measure(self, env: Any, sim: MujocoSimulator | None, obs: np.ndarray) -> Any:
        return sim.get_state(env) if sim is not None else obs

    def _normalise(self, u: np.ndarray) -> np.ndarray:
        """Env-bound actions to the ``[-1, 1]`` SAC's buffer and networks use."""
        return (2.0 * (np.asarray(u, dtype=np.float64) - self.low) / (self.high - self.low) - 1.0).astype(
            np.float32
        )

    # ------------------------------------------------------------------- loop
    def _act(self, obs: np.ndarray) -> np.ndarray:
        """MPC's action, in SAC's ``[-1, 1]``, plus ``explore_noise`` (the ensemble is
        fitted before its first plan)."""
        if self.ensemble is not None and self.model_fits == 0:
            self._fit_model()
        u = self.mpc.act(self._measure(self.env, self.sim, obs))
        share = self.mpc.last_result.proposal_share if self.mpc.last_result is not None else None
        if share is not None:
            self._shares.append(share)
        a = self._normalise(u)
        if self.config.explore_noise > 0:  # SAC's generator: unused after learning_starts
            a = a + self.rng.normal(0.0, self.config.explore_noise, a.shape).astype(np.float32)
        return np.clip(a, -1.0, 1.0)

    def _episode_ended(self) -> None:
        self.mpc.reset()

    def _learn(self) -> None:
        """The ensemble's refit when due, then SAC's updates."""
        if self.ensemble is not None and self.steps % self.config.model_every == 0:
            self._fit_model()
        super()._learn()
        if self.td is not None:
            for _ in range(self.config.gradient_steps):
                self.td.update_from(self.buffer, self.config.batch_size, self.config.value_steps)

    def _fit_model(self) -> None:
        assert self.ensemble is not None
        cfg = self.config
        data = self.buffer.get()
        metrics = self.dyn.fit(
            data.obs, self.scale(data.action), data.next_obs, epochs=cfg.model_epochs,
            patience=cfg.model_patience, stop_on="mse", seed=cfg.seed + self.model_fits,
        )  # fmt: skip
        self.model_fits += 1
        self.holdout_mse = float(metrics.holdout_mse[metrics.best_epoch])

    def _evaluate(self) -> None:
        """The MPC controller's return (its planner reseeded for this evaluation), the
        policy's alone, and the value figures of the MPC episodes."""
        cfg = self.config
        seed = self.eval_seed
        n = len(self.evals)
        value = self._value(None)
        returns: list[float] = []
        lengths: list[int] = []
        predicted: list[float] = []
        realised: list[float] = []
        shares: list[float] = []
        record = self.videos is not None and self.videos.wants(n)
        for ep, ep_shares, frames in self._evaluation_episodes(n, record):
            shares.extend(s for s in ep_shares if s is not None)
            returns.append(ep.total)
            lengths.append(len(ep.rewards))
            v = value.value(torch.as_tensor(ep.observations[:-1], dtype=torch.float32))
            predicted.append(float(v.mean()))
            realised.append(float(np.mean(_discounted_to_go(ep.rewards, cfg.gamma))))
            if frames and self.videos is not None:
                label = f"value-guided MPC at {self.steps} steps"
                self.videos.save(f"eval-{self.steps:08d}", frames, ep.rewards, label, _fps(self.eval_env))
        ret = sum(returns) / len(returns)
        policy_ret = sum(
            episode_returns(self.eval_env, lambda o: self.scale(self.learner.act(o, deterministic=True)),
                            cfg.eval_episodes, seed)
        ) / cfg.eval_episodes  # fmt: skip
        self.evals.append((self.steps, ret))
        row = dict(
            env_steps=self.steps,
            eval_return=ret,
            eval_length=float(np.mean(lengths)),
            policy_return=policy_ret,
            episodes=self.episodes,
            alpha=self.learner.alpha,
            value_predicted=float(np.mean(predicted)),
            value_realised=float(np.mean(realised)),
            eval_proposal_share=float(np.mean(shares)) if shares else math.nan,
            train_proposal_share=float(np.mean(self._shares)) if self._shares else math.nan,
            plan_ms_median=float(np.median(self._eval_plan_ms)) if self._eval_plan_ms else math.nan,
            wall_s=self.wall_s,
            **self._progress_extra(),
        )
        self._shares = []
        line = (
            f"step {self.steps}: MPC return {ret:.1f}, policy alone {policy_ret:.1f}, "
            f"value {row['value_predicted']:.1f} vs realised {row['value_realised']:.1f}, "
            f"proposals' share {row['eval_proposal_share']:.2f}"
        )
        self.log(row, step=self.steps, line=line)

    def _evaluation_episodes(
        self, n: int, record: bool
    ) -> Iterator[tuple[Episode, list[float | None], list[np.ndarray] | None]]:
        """Evaluation ``n``'s MPC episodes, each with its plans' proposal shares and (the
        first, when ``record``) its frames; their plans' milliseconds go to ``_eval_plan_ms``.

        One at a time: one controller, its planner, proposals and sampler seeded with the
        run's seed + 50 000, 60 000 and 70 000 + ``n``, carried from episode to episode.
        With ``eval_num_envs`` B: B at a time (:meth:`evaluation_batch_mpc`), episode
        ``i``'s controller seeded as the one-at-a-time controller's first episode, plus
        ``7919 i``.
        """
        cfg = self.config
        seed = self.eval_seed
        sim = self.eval_sim if self.sim is not None else None
        self._eval_plan_ms = []
        if cfg.eval_num_envs is None:
            planner = self.make_planner(cfg.seed + 50_000 + n)
            gen = torch.Generator(device=cfg.device).manual_seed(cfg.seed + 60_000 + n)
            mpc = self._make_mpc(planner, sim, gen, cfg.seed + 70_000 + n)
            for i in range(cfg.eval_episodes):
                frames: list[np.ndarray] | None = [] if record and i == 0 else None
                ep = self.play_mpc(mpc, seed + i, frames)
                self._eval_plan_ms = list(mpc.plan_ms)  # reset each episode: the last one's, as before
                yield ep, list(mpc.step_shares), frames
            return
        first = cfg.seed + 50_000 + n
        batch = self.evaluation_batch_mpc(first, seed_offsets=(20_000, 10_000))
        make = self.make_eval_env
        if record and self.videos is not None:
            make = partial(recording_env, self.videos, self.make_eval_env)
        played: Iterator[VectorEpisode] = play_vector(
            make, batch, cfg.eval_episodes, seed, cfg.eval_num_envs,
            seed_of=lambda i: first + STATE_SEED_STRIDE * i, states_of=self._vector_states(),
            frames_of=(lambda i: i == 0) if record else None,
        )  # fmt: skip
        for p in played:
            self._eval_plan_ms = list(batch.plan_ms)
            yield p.episode, p.shares, p.frames

    def _progress_extra(self) -> dict[str, Any]:
        if self.ensemble is None:
            return {}
        return dict(model_fits=self.model_fits, model_holdout_mse=self.holdout_mse)

    # ------------------------------------------------------------ checkpoints
    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        """SAC's, with the planner's, the proposals' and the model's state and the plan in progress."""
        kept = getattr(self.planner, "_kept", None)
        state: dict[str, Any] = dict(
            super().checkpoint_state(folder),
            planner_rng=self.planner.generator.get_state(),
            proposal_rng=self.proposal_gen.get_state(),
            plan=self.mpc.plan,
            since_plan=self.mpc._since_plan,
            kept=kept,
            shares=list(self._shares),
            model_fits=self.model_fits,
            holdout_mse=self.holdout_mse,
        )
        if self.td is not None:
            state["td_value"] = self.td.state_dict()
        if self.ensemble is not None:
            state["ensemble"] = self.ensemble.checkpoint()
            assert isinstance(self.mpc.rollout, TrajectorySampler)
            state["sampler_rng"] = self.mpc.rollout.generator.get_state()
        return state

    def restore_checkpoint(self, state: dict[str, Any], files: Any) -> None:
        super().restore_checkpoint(state, files)
        self.planner.generator.set_state(state["planner_rng"])
        self.proposal_gen.set_state(state["proposal_rng"])
        self.mpc._plan = state["plan"]
        self.mpc._since_plan = int(state["since_plan"])
        if hasattr(self.planner, "_kept"):
            self.planner._kept = state["kept"]
        self._shares = list(state["shares"])
        self.model_fits = int(state["model_fits"])
        self.holdout_mse = float(state["holdout_mse"])
        if self.td is not None:
            self.td.load_state_dict(state["td_value"])
        if self.ensemble is not None:
            self.ensemble.restore(state["ensemble"])
            assert isinstance(self.mpc.rollout, TrajectorySampler)
            self.mpc.rollout.generator.set_state(state["sampler_rng"])


def _discounted_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = sum_k gamma^k r_{t+k}`` to the episode's end, ``(T,)``."""
    out = np.empty(len(rewards))
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = float(rewards[t]) + gamma * g
        out[t] = g
    return out


def _fps(env: Any) -> float:
    from mbplan.video import env_fps

    return env_fps(env)
