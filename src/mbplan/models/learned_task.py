"""A task whose reward and termination are learned from the env's own transitions.

For a Gymnasium env with no torch reward (or to test a known one against its data),
PETS's and MBPO's code learn the reward beside the dynamics, and the episode's end from
the done flags. Here the reward is a regression ``r(s, a, s')`` (one deterministic
network on ``[s, a, s']``, so a reward that depends on the next state, as the
locomotion rewards do through velocities, is learnable) and termination a classifier
``p(done | s')`` trained with the terminal class up-weighted (falls are rare); both are
refitted on all real transitions whenever the dynamics are. The planners and MBPO's
rollouts use them as they use a task's torch functions: ``cost = -r`` and
``terminated = p > 0.5``.

Where the data hold terminations, the regression is fitted on the transitions that did
not end the episode, and a transition the classifier calls terminal is given the mean
reward of the terminal ones seen. The alive bonus of the MuJoCo tasks (Hopper's,
InvertedDoublePendulum's: +10 a step, lost on the step that ends the episode) makes the
reward jump at termination; one regression across that jump spent its fit on it and
was, on InvertedDoublePendulum-v5's 3 000 transitions, worse inside the balancing
regime (mean error 0.2-0.45, where that regime's rewards vary by 0.09) than a constant.

Until the first fit the reward is an untrained network and nothing terminates; once the
data hold no termination the classifier is not trained and nothing terminates either.
Each fit reports the reward's R² and the termination's accuracy and recall on a
held-out tenth of the transitions (``progress.csv`` and ``summary.json``).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from mbplan.models.ensemble import MLPModel
from mbplan.tasks import find_task, make_task
from mbplan.tasks.base import Task

#: Where an agent's reward and termination come from (``PETSConfig.reward``, MBPO's too).
REWARDS = ("task", "learned")


def task_for(
    env_id: str, reward: str, task: Task | None = None, *, seed: int = 0, device: str = "cpu"
) -> Task:
    """The task an agent runs on: ``task``, or the one registered for ``env_id``; with
    ``reward="learned"`` a :class:`LearnedTask` over it (or over the bare Gymnasium env).

    Raises:
        ValueError: an unknown ``reward``, an id mbplan has no task for (with the task's
            reward), or a ``task`` whose id is not ``env_id``.
    """
    if reward not in REWARDS:
        raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
    if task is not None and task.env_id != env_id:
        raise ValueError(f"config.env is {env_id!r} but the task is {task.env_id!r}")
    if reward == "learned":
        return LearnedTask(env_id, base=find_task(env_id) if task is None else task, seed=seed, device=device)
    return make_task(env_id) if task is None else task


def refit(model: Any, task: Task, buffer: Any, **fit_kwargs: Any) -> Any:
    """Refit the dynamics ``model`` on every transition of ``buffer`` (``fit_kwargs``:
    its fit's settings) and, where ``task`` is a :class:`LearnedTask`, the learned reward
    and termination on the same transitions; returns the dynamics' fit metrics.

    The one refit of PETS and MBPO: both learn their reward beside their dynamics.
    """
    metrics = model.fit_buffer(buffer, **fit_kwargs)
    if isinstance(task, LearnedTask):
        task.fit_buffer(buffer)
    return metrics


class LearnedTask(Task):
    """A task for ``env_id`` whose cost and termination are learned.

    Args:
        env_id: the Gymnasium id (or the id of ``base``).
        base: a task whose env (and preprocessing, defaults) to use; its reward is not
            used. ``None``: ``gymnasium.make(env_id)``.
        hidden: width of both networks' hidden layers.
        depth: hidden layers of the reward network. The defaults (64, 2) are small on
            purpose: PETS evaluates both networks at every planned step of every
            particle, and on InvertedDoublePendulum-v5's 3 000 transitions they learn as
            well as 200-wide, 3-layer ones (R² 0.99 on the held-out transitions that go
            on, both sizes; the same termination accuracy and recall; seeds 0-2) at a
            fifth of the cost per row (6.4 against 35 ms per 4 000 rows at one thread;
            BENCHMARKS.md).
        seed: seeds both networks and their fits.
        device: where the networks live.
        **env_kwargs: the env's settings.
    """

    learned = True
    cost_blocks = False  # networks: asked step by step, their numbers stay the same

    def __init__(
        self,
        env_id: str,
        base: Task | None = None,
        hidden: int = 64,
        depth: int = 2,
        seed: int = 0,
        device: str = "cpu",
        **env_kwargs: Any,
    ) -> None:
        super().__init__(**env_kwargs)
        self.env_id = env_id  # type: ignore[misc]
        self.base = base
        if base is not None:
            self.settings = base.settings  # type: ignore[misc]
            self.obs_labels = base.obs_labels  # type: ignore[misc]
            self.signals = base.signals  # type: ignore[misc]
        else:
            from mbplan.tasks.mujoco_tasks import SIGNALS

            self.signals = SIGNALS.get(env_id, ())  # type: ignore[misc]
        self.hidden, self.depth, self.seed, self.device = int(hidden), int(depth), int(seed), device
        try:
            env = self.make_env()
        except gym.error.Error as err:
            raise ValueError(
                f"unknown env id {env_id!r}: mbplan has no task for it and Gymnasium cannot make it ({err})"
            ) from None
        space, act = env.observation_space, env.action_space
        if not isinstance(space, gym.spaces.Box) or not isinstance(act, gym.spaces.Box):
            raise ValueError(f"task {env_id!r}: learning a reward needs Box observations and actions")
        self.obs_dim, self.act_dim = int(np.prod(space.shape)), int(np.prod(act.shape))
        self.reward_model = MLPModel(
            2 * self.obs_dim + self.act_dim, 1, hidden, depth, seed=seed, device=device
        )
        g = torch.Generator().manual_seed(seed + 1)
        self.done_model = _classifier(self.obs_dim, hidden, g).to(device)
        self.done_mean = torch.zeros(self.obs_dim, device=device)
        self.done_std = torch.ones(self.obs_dim, device=device)
        self.done_trained = False
        self.terminal_reward: float | None = None  # set where the reward is fitted apart from terminations
        self._last_done: tuple[Tensor, int, Tensor] | None = None  # cost()'s classification, for terminated()
        self.fits = 0
        self.metrics: dict[str, float] = dict(
            reward_r2=math.nan, done_accuracy=math.nan, done_recall=math.nan
        )

    # ------------------------------------------------------------------ task
    def make_env(self, **kwargs: Any) -> gym.Env:
        if self.base is not None:
            return self.base.make_env(**{**self.env_kwargs, **kwargs})
        return gym.make(self.env_id, **{**self.env_kwargs, **kwargs})

    def preprocess(self, state: Tensor) -> Tensor:
        return state if self.base is None else self.base.preprocess(state)

    def cost(self, state: Tensor, action: Tensor, next_state: Tensor) -> Tensor:
        """``-r(s, a, s')`` ``(B,)`` from the learned reward."""
        x = torch.cat([state, action.to(state.dtype), next_state.to(state.dtype)], dim=-1)
        mean, _ = self.reward_model.predict(x.to(self.reward_model.x_mean.device))
        reward = mean[0, :, 0].to(state.device, state.dtype)
        if self.terminal_reward is not None and self.done_trained:
            done = self.terminated(next_state)
            if not torch.compiler.is_compiling():
                # the rollouts ask terminated(next_state) right after the cost, of the same
                # tensor: keep the answer for that one call, so the classifier runs once a step
                self._last_done = (next_state, _version(next_state), done)
            reward = torch.where(done, reward.new_tensor(self.terminal_reward), reward)
        return -reward

    def terminated(self, next_state: Tensor) -> Tensor:
        """``p(done | s') > 0.5`` ``(B,)``; all False before a termination was seen.

        Where :meth:`cost` has just classified this same tensor (unchanged since), its
        answer is returned instead of running the classifier a second time.
        """
        if not self.done_trained:
            return torch.zeros(next_state.shape[0], dtype=torch.bool, device=next_state.device)
        last, self._last_done = self._last_done, None
        if last is not None and last[0] is next_state and last[1] == _version(next_state):
            return last[2]
        with torch.no_grad():
            z = (next_state.to(self.done_mean.device, torch.float32) - self.done_mean) / self.done_std
            return (self.done_model(z)[:, 0] > 0).to(next_state.device)

    @property
    def can_terminate(self) -> bool:
        return True  # known only from data; :meth:`terminated` says False until it is

    # ------------------------------------------------------------------- fit
    def fit(self, obs: Any, action: Any, next_obs: Any, reward: Any, terminated: Any) -> dict[str, float]:
        """Refit both networks on real transitions ``(n, .)``; returns their holdout figures.

        A tenth of the rows (seeded, new each fit) is held out for ``reward_r2``,
        ``done_accuracy`` and ``done_recall`` (the share of held-out terminations caught).

        Raises:
            ValueError: NaN or inf in the transitions.
        """
        s, a, n = (torch.as_tensor(np.asarray(v), dtype=torch.float32) for v in (obs, action, next_obs))
        r = torch.as_tensor(np.asarray(reward), dtype=torch.float32).reshape(-1, 1)
        d = torch.as_tensor(np.asarray(terminated), dtype=torch.bool).reshape(-1)
        a = a.reshape(len(s), -1)
        if not all(bool(torch.isfinite(t).all()) for t in (s, a, n, r)):
            raise ValueError(f"task {self.env_id!r}: NaN or inf in the transitions to learn the reward from")
        g = torch.Generator().manual_seed(self.seed + 7 * self.fits)
        self.fits += 1
        self._last_done = None  # a classification kept from before this fit is stale
        rows = len(s)
        perm = torch.randperm(rows, generator=g)
        n_hold = max(1, rows // 10) if rows >= 20 else 0
        hold, train = perm[:n_hold], perm[n_hold:]
        x = torch.cat([s, a, n], dim=1)
        ends, goes_on = train[d[train]], train[~d[train]]
        split = len(ends) > 0 and len(goes_on) >= 20  # the reward's jump at termination fitted apart
        fit_rows = goes_on if split else train
        self.reward_model.fit(
            x[fit_rows], r[fit_rows], epochs=200, patience=10, stop_on="mse", seed=self.seed + self.fits
        )
        self.terminal_reward = float(r[ends].mean()) if split else None
        metrics = _no_metrics()
        if bool(d[train].any()):
            self._fit_done(n[train], d[train], g)
        if n_hold:
            with torch.no_grad():
                pred = -self.cost(s[hold], a[hold], n[hold]).reshape(-1, 1)
            resid = ((pred - r[hold]) ** 2).sum()
            total = ((r[hold] - r[hold].mean()) ** 2).sum()
            metrics["reward_r2"] = float(1 - resid / total) if float(total) > 0 else math.nan
            if self.done_trained:
                with torch.no_grad():
                    guess = self.terminated(n[hold]).cpu()
                metrics["done_accuracy"] = float((guess == d[hold]).float().mean())
                if bool(d[hold].any()):
                    metrics["done_recall"] = float(guess[d[hold]].float().mean())
        self.metrics = metrics
        return metrics

    def fit_buffer(self, buffer: Any) -> dict[str, float]:
        """:meth:`fit` on every transition of a :class:`~mbplan.buffer.ReplayBuffer`."""
        data = buffer.get()
        return self.fit(data.obs, data.action, data.next_obs, data.reward, data.terminated)

    def _fit_done(self, states: Tensor, done: Tensor, g: torch.Generator, epochs: int = 30) -> None:
        dev = self.done_mean.device
        self.done_mean = states.mean(dim=0).to(dev)
        self.done_std = states.std(dim=0).clamp_min(1e-6).to(dev)
        z = ((states.to(dev) - self.done_mean) / self.done_std).float()
        y = done.float().to(dev).unsqueeze(1)
        pos = float(y.sum())
        weight = torch.tensor([(len(y) - pos) / max(pos, 1.0)], device=dev)  # the rare class weighs as much
        loss_fn = nn.BCEWithLogitsLoss(pos_weight=weight)
        opt = torch.optim.Adam(self.done_model.parameters(), lr=1e-3, weight_decay=1e-5)
        batches = math.ceil(len(z) / 256)
        for _ in range(max(epochs, math.ceil(3000 / batches))):  # at least 3 000 steps on small data
            order = torch.randperm(len(z), generator=g).to(dev)
            for lo in range(0, len(z), 256):
                idx = order[lo : lo + 256]
                opt.zero_grad(set_to_none=True)
                loss_fn(self.done_model(z[idx]), y[idx]).backward()
                opt.step()
        self.done_trained = True

    # ----------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Both networks, the classifier's normaliser and the fit counter (plain data)."""
        return dict(
            reward=self.reward_model.checkpoint(),
            done=copy.deepcopy(self.done_model.state_dict()),
            done_mean=self.done_mean.clone(),
            done_std=self.done_std.clone(),
            done_trained=self.done_trained,
            terminal_reward=self.terminal_reward,
            fits=self.fits,
            metrics=dict(self.metrics),
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self._last_done = None
        self.reward_model.restore(state["reward"])
        self.done_model.load_state_dict(state["done"])
        self.done_mean, self.done_std = state["done_mean"], state["done_std"]
        self.done_trained, self.fits = bool(state["done_trained"]), int(state["fits"])
        self.terminal_reward = state.get("terminal_reward")  # None in checkpoints from before the split
        self.metrics = dict(state["metrics"])


def _no_metrics() -> dict[str, float]:
    return dict(reward_r2=math.nan, done_accuracy=math.nan, done_recall=math.nan)


def _classifier(obs_dim: int, hidden: int, g: torch.Generator) -> nn.Module:
    """A 2-layer SiLU MLP giving the logit of ``done`` ``(B, 1)``, initialised from ``g``."""
    net = nn.Sequential(
        nn.Linear(obs_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 1)
    )
    with torch.no_grad():
        for layer in net:
            if isinstance(layer, nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.copy_(torch.rand(layer.weight.shape, generator=g) * 2 * bound - bound)
                layer.bias.zero_()
    return net


def _version(t: Tensor) -> int:
    """``t``'s in-place version counter; -1 for an inference tensor, which keeps none (the
    planners' rollouts run under inference mode and do not modify a state in place)."""
    return -1 if t.is_inference() else int(t._version)
