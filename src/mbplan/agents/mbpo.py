"""MBPO: model-based policy optimisation (Janner et al. 2019).

SAC learns mostly from short imagined rollouts that branch off real states, so each
real step can pay for many policy updates without the long-horizon compounding error
of a learned model. The loop, per real env step once ``learning_starts`` random steps
have been taken:

1. every ``model_train_freq`` steps: refit the probabilistic ensemble on *all* real
   transitions (holdout early stopping, elites; the previous weights and Adam state
   continue), set the rollout length ``k`` from the linear schedule, and roll
   ``rollout_batch_size`` states drawn from the real buffer ``k`` steps forward under
   the current policy. Each branch steps through one elite member chosen at random per
   state and a sample of that member's Gaussian; the task's reward is computed from the
   predicted transition and its termination function ends branches inside the model.
   The model transitions go into a model buffer holding ``retain_epochs`` epochs of
   rollouts;
2. take one env step with the current (stochastic) policy, into the real buffer;
3. ``gradient_steps`` SAC updates (``G``), each on a batch of which ``real_ratio``
   comes from the real buffer and the rest from the model buffer.

Rewards inside the model come from the task's torch reward (``-cost``), exact from
observations for Pendulum, InvertedPendulum and Reacher, approximated for HalfCheetah
and Hopper, whose observations omit the x position (README: the trapezoid of the
observed x-velocities).

Everything the SAC agent checkpoints is checkpointed here too, plus the ensemble
(weights, normalisers, elites, Adam state), the model buffer and the counters.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mbplan.agents.sac import SAC, SACConfig
from mbplan.buffer import ReplayBuffer, TransitionBatch
from mbplan.models.ensemble import ensemble_dynamics, member_groups
from mbplan.models.learned_task import REWARDS, refit, task_for
from mbplan.runs import read_file
from mbplan.settings import SettingError, setting
from mbplan.speed import Choice, choose_gradient_steps
from mbplan.tasks import Task, agent_settings, resolve_reward
from mbplan.training import IMPROVEMENT, STOP_ON

#: The per-env defaults live on each task (``Task.settings`` for ``"mbpo"``); why they are what
#: they are. From the MBPO paper's configurations where it has the env
#: (InvertedPendulum: 250-step epochs, k = 1, and G = 20, where the paper's config has
#: 10: measured, 20 reaches the 1 000 ceiling after a median 1 750 env steps on 3 seeds
#: against 2 250 with 10; on a CPU that multiplies in float32 it takes the paper's 10,
#: which halves the products that set the step's time there and holds the same return
#: within 5 000 steps (BENCHMARKS.md, "The commands as typed"); Hopper: k from 1 to
#: 15 over epochs 20-100, target entropy -1; HalfCheetah: k = 1, target entropy -3;
#: 5 000 random steps first on the locomotion tasks). Pendulum is not in the paper: its
#: episodes are 200 steps and it starts learning after one random episode; its smooth
#: 3-D dynamics are learned well from a few hundred steps, so it refits every 100 steps,
#: rolls k = 5 and takes G = 30 (measured on 3 seeds: SAC's final return after a median
#: 600 env steps, against 900 with G = 20 and 1 500 and more with the paper's usual
#: 250-step refits and k = 1; G = 40 was unstable).
#: The paper's holdout patience of 5 epochs suits its thousands of transitions; on a
#: few hundred (1-3 batches an epoch) it stops a refit early: on 500 random Pendulum
#: steps patience 25 gave a 5x lower holdout MSE (0.0087 against 0.044), so the small
#: envs use 25. Refits stop on the holdout MSE, as the paper's code does; Pendulum and
#: InvertedPendulum keep the holdout NLL their figures were measured with (Pendulum on
#: the MSE was no faster on two seeds, BENCHMARKS.md). The paper's code counts a holdout
#: improvement only when it is over 1% (relative), which ends Hopper's refits once they
#: creep; the small envs keep "any improvement", as their figures were measured.
#: The refits' defaults are the paper's code's (``mbpo/models/bnn.py``): each member
#: keeps its own best holdout MSE and weights, an epoch counts when any member gains
#: over 1% on its own best, a refit stops after 6 epochs that do not count (its
#: ``max_epochs_since_update = 5`` breaks once the count exceeds 5), and at most 5 000
#: rows are held out; the small envs keep the members' mean score and the uncapped
#: holdout their figures were measured with. The rollout schedule counts epochs from
#: the end of the random phase, as the paper's epoch counter does, and Hopper's is the
#: paper's ``[20, 150, 1, 15]``.
#: MBPO's G where the updates' products are fast (the paper's Hopper and HalfCheetah count).
GRADIENT_STEPS = 20
#: Rows per ensemble call during rollouts (bounds the forward's memory).
ROLLOUT_CHUNK = 25_000


@dataclass
class MBPOConfig(SACConfig):
    """MBPO's settings: SAC's (see :class:`SACConfig`) and the model's.

    Attributes:
        gradient_steps: G, SAC updates per env step; unset (auto; None from Python): MBPO's
            20, or ``float32_gradient_steps`` on a CPU that multiplies in float32
            (mbplan.speed.choose_gradient_steps).
        float32_gradient_steps: the G an auto run takes on a CPU without native
            bfloat16, where its products run in float32 and set the step's time; a task
            names it where its return was measured to hold there (None: 20 there too).
        model_train_freq: env steps between model refits and rollouts.
        epoch_length: env steps per epoch (the unit of the rollout schedule and of
            the model buffer's retention).
        rollout_batch_size: branches started per refit.
        rollout_schedule: ``(epoch_a, epoch_b, k_a, k_b)``: the rollout length is
            ``k_a`` up to epoch ``epoch_a``, ``k_b`` from epoch ``epoch_b``, linear in
            between.
        retain_epochs: epochs of model rollouts the model buffer keeps.
        real_ratio: fraction of each SAC batch drawn from real data.
        ensemble_size: members of the probabilistic ensemble.
        num_elites: members used in rollouts.
        model_hidden: width of the members' hidden layers.
        model_depth: hidden layers per member.
        model_epochs: the most epochs per refit.
        model_patience: holdout early-stopping patience (epochs).
        model_stop_on: the holdout score early stopping watches: ``"mse"`` (the
            paper's) or ``"nll"``.
        model_min_improvement: the relative holdout improvement that resets the
            patience (the paper's code: 0.01).
        model_improvement: ``"member"`` (the paper's code: any member beats its own
            best, each member's best weights restored) or ``"mean"`` (the members'
            mean score); see :class:`mbplan.training.TrainConfig`.
        model_max_holdout: the most holdout rows (the paper's code: 5 000).
        reward: ``"task"`` (the task's torch reward and termination inside the model)
            or ``"learned"`` (both learned from the real transitions at every refit, as
            the paper's code learns the reward:
            :class:`~mbplan.models.learned_task.LearnedTask`), or ``"auto"`` (task
            where mbplan has a task for env, else learned; the command line's default).
        holdout_ratio: share of the real data held out for early stopping and elites.
        bfloat16: as SAC's, but unset (auto; None from Python) by default: on where the device runs
            bfloat16 natively (measured to learn as float32 does: BENCHMARKS.md).
    """

    gradient_steps: int | None = setting(None, low=1)  # type: ignore[assignment]
    float32_gradient_steps: int | None = setting(None, low=1)
    model_train_freq: int = setting(250, low=1)
    epoch_length: int = setting(1000, low=1)
    rollout_batch_size: int = setting(100_000, low=1)
    rollout_schedule: tuple[int, int, int, int] = setting(
        (20, 100, 1, 1), low=0, metavar=("EPOCH_A", "EPOCH_B", "K_A", "K_B")
    )
    retain_epochs: int = setting(1, low=1)
    real_ratio: float = setting(0.05, low=0.0, high=1.0)
    ensemble_size: int = setting(7, low=1)
    num_elites: int = setting(5, low=1)
    model_hidden: int = setting(200, low=1)
    model_depth: int = setting(4, low=1)
    model_epochs: int = setting(200, low=1)
    model_patience: int = setting(6, low=1)
    model_stop_on: str = setting("mse", choices=STOP_ON)
    model_min_improvement: float = setting(0.01, low=0.0)
    model_improvement: str = setting("member", choices=IMPROVEMENT)
    model_max_holdout: int | None = setting(5000, low=1)
    holdout_ratio: float = setting(0.2, low=0.0, low_open=True, high=0.9)
    reward: str = setting("task", choices=("auto", *REWARDS))
    bfloat16: bool | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self.reward = str(resolve_reward(self.env, self.reward))
        if min(self.rollout_schedule[2:]) < 1:
            raise SettingError(f"rollout_schedule's K_A, K_B must be >= 1, got {self.rollout_schedule}")
        if self.num_elites > self.ensemble_size:
            raise SettingError(
                f"num_elites must be <= ensemble_size ({self.ensemble_size}), got {self.num_elites}"
            )
        if self.learning_starts < 1:
            raise SettingError("learning_starts must be >= 1 for MBPO (real steps before its first model)")

    def gradient_steps_choice(self) -> Choice[int]:
        """G resolved for this device (:func:`~mbplan.speed.choose_gradient_steps`), and why."""
        return choose_gradient_steps(
            self.gradient_steps, GRADIENT_STEPS, self.float32_gradient_steps, self.device
        )

    def updates_per_step(self) -> int:
        """The G this device takes (:meth:`gradient_steps_choice`)."""
        return self.gradient_steps_choice().value

    def speed(self) -> dict[str, Choice]:
        """``gradient_steps`` resolved, then SAC's ``compile`` (its updates counted at that G)
        and ``bfloat16``."""
        return {"gradient_steps": self.gradient_steps_choice(), **super().speed()}

    @classmethod
    def for_env(cls, env: str | Task, **overrides: Any) -> MBPOConfig:
        """The task's settings for ``"mbpo"`` (``Task.settings``), then ``overrides`` (None ignored).

        Args:
            env: a task, or the id (or ``module:attr``) of one.
        """
        env_id, values = agent_settings(env, "mbpo", overrides)
        if "rollout_schedule" in values:
            values["rollout_schedule"] = tuple(int(v) for v in values["rollout_schedule"])
        return cls(env=env_id, **values)


def rollout_length(schedule: tuple[int, int, int, int], epoch: float) -> int:
    """MBPO's linear schedule: ``k`` at ``epoch`` (see :class:`MBPOConfig`)."""
    e_a, e_b, k_a, k_b = schedule
    if epoch <= e_a or e_b <= e_a:
        return int(k_a if epoch <= e_a else k_b)
    frac = min(1.0, (epoch - e_a) / (e_b - e_a))
    return int(k_a + frac * (k_b - k_a))


def _blocks(batch: TransitionBatch, g: int) -> TransitionBatch:
    """``(g * m, ...)`` fields as ``(g, m, ...)``: ``g`` consecutive batches of ``m``."""
    return batch.apply(lambda a: a.reshape(g, -1, *a.shape[1:]))


class MBPO(SAC, name="mbpo", config=MBPOConfig, label="MBPO"):
    """An MBPO run (see the module docstring): :class:`~mbplan.agents.loop.RunLoop`'s arguments,
    and ``task`` (made from ``config.env`` when None)."""

    help = "SAC on short branched rollouts of a probabilistic ensemble"
    cli_defaults = {"reward": "auto"}

    @classmethod
    def report(cls, summary: dict[str, Any]) -> str:
        return f"{super().report(summary)}, {summary['s_per_env_step']:.3f} s/env step"

    # G left to auto keeps, on resume, what the run chose (on whatever CPU it started);
    # the float32 count only feeds that choice, so it may differ from the checkpoint's
    KEPT_CHOICES = (*SAC.KEPT_CHOICES, "gradient_steps")
    FREE_SETTINGS = (*SAC.FREE_SETTINGS, "float32_gradient_steps")
    # settings older runs were made with before the setting existed
    LEGACY_SETTINGS = {
        **SAC.LEGACY_SETTINGS,
        "model_stop_on": "nll",
        "model_min_improvement": 0.0,
        "model_improvement": "mean",
        "model_max_holdout": None,
        "reward": "task",
    }

    def __init__(
        self, config: MBPOConfig, out: str | Path, quiet: bool = False, task: Task | None = None
    ) -> None:
        # unknown ids fail here, before any work
        task = task_for(config.env, config.reward, task, seed=config.seed, device=config.device)
        task.check(task.make_env())  # and a bad task (a cost of the wrong shape, ...)
        super().__init__(config, out, quiet, task=task)
        self.task: Task = task
        assert isinstance(self.config, MBPOConfig)
        config = self.config  # with compile and bfloat16 settled
        self.config: MBPOConfig = config
        dev = torch.device(config.device)
        self.ensemble, self.model = ensemble_dynamics(
            self.task, self.obs_dim, self.act_dim, members=config.ensemble_size, hidden=config.model_hidden,
            depth=config.model_depth, num_elites=config.num_elites, seed=config.seed, device=dev,
        )  # fmt: skip
        self.model_rng = torch.Generator(device=dev).manual_seed(config.seed + 31)
        self.k = rollout_length(config.rollout_schedule, 0)
        self.model_buffer = ReplayBuffer(
            self.obs_dim, self.act_dim, self._model_capacity(self.k), config.seed + 3
        )
        self.model_fits = 0
        self.holdout_mse = math.nan
        self.model_s = 0.0  # seconds refitting and rolling out, for the time breakdown
        self.low_t = torch.as_tensor(self.low, dtype=torch.float32, device=dev)
        self.high_t = torch.as_tensor(self.high, dtype=torch.float32, device=dev)

    def _model_capacity(self, k: int) -> int:
        cfg = self.config
        per_epoch = cfg.rollout_batch_size * k * math.ceil(cfg.epoch_length / cfg.model_train_freq)
        return int(per_epoch * cfg.retain_epochs)

    # ------------------------------------------------------------------ model
    def _fit_model(self) -> None:
        cfg = self.config
        metrics = refit(
            self.model,
            self.task,
            self.buffer,
            epochs=cfg.model_epochs,
            patience=cfg.model_patience,
            stop_on=cfg.model_stop_on,
            min_improvement=cfg.model_min_improvement,
            improvement=cfg.model_improvement,
            max_holdout=cfg.model_max_holdout,
            holdout_ratio=cfg.holdout_ratio,
            seed=cfg.seed + self.model_fits,
        )
        self.model_fits += 1
        self.holdout_mse = float(np.mean(metrics.member_holdout_mse))  # the restored members'

    @property
    def epoch(self) -> float:
        """Epochs of learning so far: env steps after the random phase over ``epoch_length``
        (the paper's epoch counter starts after its initial exploration)."""
        return max(0, self.steps - self.config.learning_starts) / self.config.epoch_length

    def _set_rollout_length(self) -> None:
        """``k`` for the current epoch; the model buffer grows or shrinks with it (newest kept)."""
        k = rollout_length(self.config.rollout_schedule, self.epoch)
        if k == self.k:
            return
        self.k = k
        old = self.model_buffer
        new = ReplayBuffer(self.obs_dim, self.act_dim, self._model_capacity(k))
        new.rng = old.rng
        if len(old):
            keep = min(len(old), new.capacity)
            new.add_batch(*vars(old.get(np.arange(len(old) - keep, len(old)))).values())
        self.model_buffer = new

    def scale_t(self, a: Tensor) -> Tensor:
        """``[-1, 1]`` actions to the env's bounds, in torch."""
        return self.low_t + (a + 1.0) * 0.5 * (self.high_t - self.low_t)

    @torch.no_grad()
    def _step_model(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One imagined step for ``(B, nx)`` states under the policy.

        Each row goes through one elite chosen uniformly at random and draws its next
        state from that member's Gaussian. Returns actions in ``[-1, 1]``, next
        states, rewards and terminations.
        """
        act = self.learner.actor.act(obs, generator=self.learner.generator)
        elites = torch.as_tensor(self.ensemble.elites, device=obs.device)
        e = self.ensemble.num_members
        member = elites[
            torch.randint(len(elites), (obs.shape[0],), generator=self.model_rng, device=obs.device)
        ]
        # rows grouped by member into equal (E, m) blocks; padding rows are computed and dropped
        idx, valid = member_groups(member, e)
        mean, var = self.model.predict(obs[idx], act[idx])
        noise = torch.randn(mean.shape, generator=self.model_rng, device=mean.device, dtype=mean.dtype)
        nxt = torch.empty_like(obs)
        nxt[idx[valid]] = (mean + var.sqrt() * noise)[valid].to(obs.dtype)
        reward = -self.task.cost(obs, self.scale_t(act), nxt)
        return act, nxt, reward, self.task.terminated(nxt)  # all False for tasks that never end

    def _rollout(self) -> int:
        """Branch ``rollout_batch_size`` real states ``k`` steps into the model buffer."""
        cfg = self.config
        dev = self.learner.device
        starts = self.buffer.sample(cfg.rollout_batch_size).obs
        added = 0
        for lo in range(0, len(starts), ROLLOUT_CHUNK):
            obs = torch.as_tensor(starts[lo : lo + ROLLOUT_CHUNK], device=dev)
            for _ in range(self.k):
                if obs.shape[0] == 0:
                    break
                act, nxt, reward, done = self._step_model(obs)
                keep = torch.isfinite(nxt).all(dim=1) & torch.isfinite(reward)
                if not bool(keep.all()):  # a diverged branch ends; its step is not stored
                    obs, act, nxt, reward, done = obs[keep], act[keep], nxt[keep], reward[keep], done[keep]
                trunc = torch.zeros_like(done)
                self.model_buffer.add_batch(*(t.cpu().numpy() for t in (obs, act, nxt, reward, done, trunc)))
                added += obs.shape[0]
                obs = nxt[~done]
        return added

    # ------------------------------------------------------------------- loop
    def _learn(self) -> None:
        cfg = self.config
        if (self.steps - cfg.learning_starts) % cfg.model_train_freq == 0:
            t0 = time.perf_counter()
            self._fit_model()
            self._set_rollout_length()
            self._rollout()
            self.model_s += time.perf_counter() - t0
        # All G batches in one draw per buffer: the buffers do not change between the
        # updates, and each buffer's generator yields the same indices drawn at once as
        # drawn batch by batch, so this is the same sampling with one gather, not 2 G.
        g, b = cfg.gradient_steps, cfg.batch_size
        assert g is not None  # settled when the run was made
        n_real = int(round(b * cfg.real_ratio))
        if n_real >= b or len(self.model_buffer) == 0:
            batches = _blocks(self.buffer.sample(g * b), g)
        elif n_real == 0:
            batches = _blocks(self.model_buffer.sample(g * b), g)
        else:
            real = _blocks(self.buffer.sample(g * n_real), g)
            model = _blocks(self.model_buffer.sample(g * (b - n_real)), g)
            batches = real.apply(lambda r, m: np.concatenate([r, m], axis=1), model)
        for i in range(g):
            self.learner.update(batches.apply(lambda a, i=i: a[i]))

    # ------------------------------------------------------------ checkpoints
    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        """SAC's, with the ensemble, the model buffer (a file) and the model's counters."""
        self.model_buffer.save(folder / "model_buffer.npz")
        return dict(
            super().checkpoint_state(folder),
            ensemble=self.ensemble.checkpoint(),
            model_rng=self.model_rng.get_state(),
            k=self.k,
            model_fits=self.model_fits,
            holdout_mse=self.holdout_mse,
            model_s=self.model_s,
        )

    def read_checkpoint_files(self, folder: Path, state: dict[str, Any]) -> dict[str, ReplayBuffer]:
        files = super().read_checkpoint_files(folder, state)
        return {**files, "model_buffer": read_file(folder / "model_buffer.npz", ReplayBuffer.load)}

    def restore_checkpoint(self, state: dict[str, Any], files: dict[str, ReplayBuffer]) -> None:
        super().restore_checkpoint(state, files)
        self.ensemble.restore(state["ensemble"])
        self.model_rng.set_state(state["model_rng"])
        self.k = int(state["k"])
        self.model_buffer = files["model_buffer"]
        self.model_fits = int(state["model_fits"])
        self.holdout_mse = float(state["holdout_mse"])
        self.model_s = float(state["model_s"])

    def _progress_extra(self) -> dict[str, Any]:
        return dict(
            rollout_length=self.k,
            model_buffer=len(self.model_buffer),
            model_fits=self.model_fits,
            model_holdout_mse=self.holdout_mse,
            model_s=self.model_s,
            **self.learned_task_figures(),
        )
