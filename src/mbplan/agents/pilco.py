"""PILCO: probabilistic inference for learning control (Deisenroth & Rasmussen 2011).

Each trial, top to bottom:

1. fit the GP dynamics (:class:`~mbplan.models.gp.GaussianProcess`) on every
   transition so far: inputs ``(policy features of x_t, u_t)``, targets
   ``x_{t+1} - x_t``;
2. evaluate the policy analytically: push ``x_0 ~ N(mu_0, S_0)`` through policy and GP
   by moment matching (:func:`propagate`) and sum the closed-form expected costs over
   the horizon; its gradient comes from autograd through the whole cascade, and
   L-BFGS minimises it;
3. run the policy on the real env for the horizon, record predicted against actual,
   add the transitions, checkpoint.

The first trial applies uniformly random actions. The checkpoint after each real
trial holds the data, the GP, the policy, the generator states and the per-trial
record, so a stopped run loses at most the optimisation in progress; ``resume``
continues after the last trial.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mbplan.agents.evaluation import Episode
from mbplan.agents.loop import RunLoop
from mbplan.agents.pilco_math import (
    LinearPolicy,
    RBFPolicy,
    augment_trig,
    saturating_cost_moments,
    squash,
    squash_moments,
)
from mbplan.models.gp import GaussianProcess
from mbplan.settings import check_settings, setting
from mbplan.tasks import Task, make_task
from mbplan.video import EpisodeVideos, env_fps, recording_env


@dataclass
class PILCOSpec:
    """What PILCO needs to know of a task; states are the env's own float64 state.

    Attributes:
        env: Gymnasium id.
        angles: state dimensions that are angles (get sin/cos features).
        policy_inputs: indices into the augmented state ``(x, sin angles, cos angles)``.
        dyn_inputs: the GP's input features (the action is appended).
        cost_inputs: features of the saturating cost.
        cost_target: ``z`` in feature space.
        cost_matrix: ``C`` with ``W = C^T C / width^2``: ``C (y - z)`` is the distance vector.
        cost_width: the saturating cost's width.
        u_max: action bounds ``(nu,)``.
        horizon: steps per trial (and of the policy evaluation).
        init_mean: ``mu_0``.
        init_std: ``S_0 = init_std^2 I``.
        dt: seconds per step.
        labels: names of the state dimensions, for the plots.
    """

    env: str
    angles: list[int]
    policy_inputs: list[int]
    dyn_inputs: list[int]
    cost_inputs: list[int]
    cost_target: list[float]
    cost_matrix: list[list[float]]
    cost_width: float
    u_max: list[float]
    horizon: int
    init_mean: list[float]
    init_std: float
    dt: float
    labels: list[str] = field(default_factory=list)

    @property
    def state_dim(self) -> int:
        """Dimension of the state."""
        return len(self.init_mean)

    def cost_weight(self) -> Tensor:
        """``W = C^T C / width^2``."""
        c = torch.tensor(self.cost_matrix, dtype=torch.float64)
        return c.T @ c / self.cost_width**2

    def features(self, x: Tensor) -> Tensor:
        """Augmented states ``(B, d) -> (B, d + 2a)`` of deterministic states."""
        if not self.angles:
            return x
        a = x[:, self.angles]
        return torch.cat([x, torch.sin(a), torch.cos(a)], dim=1)

    def cost(self, x: Tensor) -> Tensor:
        """Saturating cost ``(B,)`` of deterministic states ``(B, d)``."""
        y = self.features(x)[:, self.cost_inputs] - torch.tensor(self.cost_target, dtype=x.dtype)
        w = self.cost_weight().to(x.dtype)
        return 1 - torch.exp(-0.5 * ((y @ w) * y).sum(-1))


def spec_for(task: Task) -> PILCOSpec:
    """The :class:`PILCOSpec` a task carries (``Task.pilco_spec``).

    Raises:
        ValueError: the task has none; the message says what PILCO needs.
    """
    if task.pilco_spec is None:
        raise ValueError(
            f"PILCO needs a task with a pilco_spec (the state it propagates: angles, policy, dynamics and "
            f"cost inputs, cost target and width, u_max, horizon, start distribution, dt); "
            f"{task.env_id!r} has none. Tasks that have one: {', '.join(pilco_tasks())}"
        )
    return PILCOSpec(env=task.env_id, **task.pilco_spec)


def pilco_tasks() -> list[str]:
    """Ids of the registered tasks PILCO can learn."""
    from mbplan.tasks import TASKS

    return sorted(k for k, t in TASKS.items() if getattr(t, "pilco_spec", None) is not None)


def propagate(
    m: Tensor, s: Tensor, policy: LinearPolicy | RBFPolicy, gp: GaussianProcess, spec: PILCOSpec
) -> tuple[Tensor, Tensor]:
    """One moment-matched step ``N(m, s) -> N(m', s')`` under policy and GP.

    Args:
        m: ``(d,)`` state mean.
        s: ``(d, d)`` state covariance.
        policy: the controller (its pre-action is squashed into ``u_max``).
        gp: the fitted dynamics GP over ``(dyn features, u)`` predicting ``x' - x``.
        spec: the task's indices and bounds.
    """
    d = m.shape[0]
    u_max = torch.tensor(spec.u_max, dtype=m.dtype)
    ma, sa = augment_trig(m, s, spec.angles)
    pi = spec.policy_inputs
    mp, sp = ma[pi], sa[pi][:, pi]
    mt, st, vt = policy.moments(mp, sp)  # pre-action
    cov_a_t = sa[:, pi] @ vt  # Cov[aug, pre-action]
    mu, su, vu = squash_moments(mt, st, u_max)
    cov_a_u = cov_a_t @ vu  # Cov[aug, u] = Cov[aug, pre] s_pre^-1 Cov[pre, u]
    # joint (aug, u)
    mj = torch.cat([ma, mu])
    sj = torch.cat([torch.cat([sa, cov_a_u], 1), torch.cat([cov_a_u.T, su], 1)], 0)
    gi = list(spec.dyn_inputs) + list(range(ma.shape[0], ma.shape[0] + mu.shape[0]))
    mg, sg = mj[gi], sj[gi][:, gi]
    md, sd, vd = gp.moment_match(mg, sg)
    cov_x_d = sj[:d][:, gi] @ vd  # Cov[x, delta]
    m_next = m + md
    s_next = s + sd + cov_x_d + cov_x_d.T
    return m_next, 0.5 * (s_next + s_next.T)


def predict_trajectory(
    policy: LinearPolicy | RBFPolicy, gp: GaussianProcess, spec: PILCOSpec, horizon: int | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Moment-matched rollout from ``N(mu_0, S_0)``.

    Returns:
        means ``(H + 1, d)``, covariances ``(H + 1, d, d)``, expected costs ``(H,)`` and
        their variances ``(H,)`` (costs of ``x_1 .. x_H``).
    """
    h = spec.horizon if horizon is None else horizon
    m = torch.tensor(spec.init_mean, dtype=torch.float64)
    s = spec.init_std**2 * torch.eye(spec.state_dim, dtype=torch.float64)
    w = spec.cost_weight()
    z = torch.tensor(spec.cost_target, dtype=torch.float64)
    ci = spec.cost_inputs
    means, covs, costs, cost_vars = [m], [s], [], []
    for _ in range(h):
        m, s = propagate(m, s, policy, gp, spec)
        ma, sa = augment_trig(m, s, spec.angles)
        c, cv = saturating_cost_moments(ma[ci], sa[ci][:, ci], z, w)
        means.append(m)
        covs.append(s)
        costs.append(c)
        cost_vars.append(cv)
    return torch.stack(means), torch.stack(covs), torch.stack(costs), torch.stack(cost_vars)


@dataclass
class PILCOConfig:
    """Every setting of a PILCO run (written to ``config.json``).

    Attributes:
        env: the id of a task with a ``pilco_spec`` (:func:`pilco_tasks`: the
            cart-pole swing-up, the pendulum) or module:attr.
        trials: real trials after the random one.
        seed: seeds the env, the initial policy and the GP's subsets.
        horizon: steps per trial (the spec's by default).
        policy: ``"rbf"`` or ``"linear"``.
        basis_functions: RBF centres.
        opt_iterations: L-BFGS iterations per trial.
        restarts: extra L-BFGS runs per trial from fresh random policies; the best is kept.
        gp_iterations: L-BFGS iterations of the GP fit.
        sparse_threshold: data size beyond which the GP is sparse (FITC).
        num_inducing: inducing inputs of the sparse GP.
        stop_when_solved: end the run at the first solved trial.
        video: record episodes as MP4 and GIF in DIR/videos, the step and return on
            each frame, joined into videos/learning.mp4 at the end.
        video_every: record every N-th trial (and the last); about five over the run
            when None.
    """

    env: str = "mbplan/CartPoleSwingUp-v0"
    trials: int = setting(10, low=1)
    seed: int = 0
    horizon: int | None = setting(None, low=1)
    policy: str = setting("rbf", choices=("rbf", "linear"))
    basis_functions: int = setting(50, low=1)
    opt_iterations: int = setting(100, low=1)
    restarts: int = setting(0, low=0)
    gp_iterations: int = setting(100, low=1)
    sparse_threshold: int = setting(240, low=1)
    num_inducing: int = setting(120, low=1)
    stop_when_solved: bool = False
    video: bool = False
    video_every: int | None = setting(None, low=1)

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass
class TrialRecord:
    """One real trial: what was predicted, what happened, how long it took."""

    trial: int
    predicted_cost: float
    actual_cost: float
    last_second_cost: float
    solved: bool
    gp_s: float
    opt_s: float
    env_return: float
    num_points: int
    sparse: bool
    extra: dict[str, Any] = field(default_factory=dict)


class PILCO(RunLoop, name="pilco", config=PILCOConfig):
    """The PILCO loop with checkpoints (see the module docstring).

    Args:
        config: the run's settings.
        out: the run directory.
        quiet: no per-trial lines.

    Raises:
        ValueError: for an env PILCO has no spec for, or a bad policy name.
    """

    help = "GP dynamics, moment matching, analytic policy gradients"
    FREE_SETTINGS = ("trials", "video", "video_every")
    on_stop = "drop"  # a trial's optimisation cannot be stopped half-way and continued

    @classmethod
    def report(cls, summary: dict[str, Any]) -> str:
        solved = f"solved at trial {summary['trials_to_solve']}" if summary["solved"] else "not solved"
        return f"{solved}; {summary['experience_s']:.1f} s of experience"

    def __init__(
        self, config: PILCOConfig, out: str | Path, quiet: bool = False, task: Task | None = None
    ) -> None:
        self.task = make_task(config.env) if task is None else task
        if self.task.env_id != config.env:
            raise ValueError(f"config.env is {config.env!r} but the task is {self.task.env_id!r}")
        base = spec_for(self.task)
        super().__init__(config, out, quiet)
        self.spec = PILCOSpec(**{**asdict(base), "horizon": config.horizon or base.horizon})
        self.videos = (
            EpisodeVideos(out, config.trials + 1, config.video_every, say=self.say) if config.video else None
        )
        self.env = recording_env(self.videos, self.task.make_env, max_episode_steps=self.spec.horizon)
        self.gp = GaussianProcess(
            sparse_threshold=config.sparse_threshold,
            num_inducing=config.num_inducing,
            iterations=config.gp_iterations,
            seed=config.seed,
        )
        self.policy = self._new_policy(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.inputs: list[np.ndarray] = []
        self.targets: list[np.ndarray] = []
        self.records: list[TrialRecord] = []
        self.trial = 0  # next trial to run; trial 0 is the random one

    # ------------------------------------------------------------------ parts
    def _new_policy(self, seed: int) -> LinearPolicy | RBFPolicy:
        spec = self.spec
        n_in = len(spec.policy_inputs)
        nu = len(spec.u_max)
        if self.config.policy == "linear":
            return LinearPolicy(n_in, nu, seed=seed)
        # PILCO's initialisation: centres drawn from the start distribution's features,
        # small random pseudo-targets, unit length-scales (0.7 on sin/cos features).
        m0 = torch.tensor(spec.init_mean, dtype=torch.float64)
        s0 = spec.init_std**2 * torch.eye(spec.state_dim, dtype=torch.float64)
        ma, sa = augment_trig(m0, s0, spec.angles)
        pi = spec.policy_inputs
        trig = {spec.state_dim + i for i in range(2 * len(spec.angles))}
        ell = torch.tensor([0.7 if i in trig else 1.0 for i in pi], dtype=torch.float64)
        return RBFPolicy(
            n_in,
            nu,
            self.config.basis_functions,
            center_mean=ma[pi],
            center_std=torch.sqrt(torch.diagonal(sa)[pi]).clamp_min(1e-3),
            lengthscales=ell,
            seed=seed,
        )

    def _reset_env(self, rng: np.random.Generator) -> np.ndarray:
        seed = int(rng.integers(2**31))
        self.env.reset(seed=seed)
        raw: Any = self.env.unwrapped
        spec = self.spec
        x0 = np.asarray(spec.init_mean) + spec.init_std * rng.standard_normal(spec.state_dim)
        if spec.env == "Pendulum-v1":
            raw.state = x0.copy()  # Gymnasium keeps (theta, theta_dot) unwrapped
        else:
            raw.set_state(x0)
        return x0

    def _state(self) -> np.ndarray:
        raw: Any = self.env.unwrapped
        return np.array(raw.state, dtype=np.float64)

    def _act(self, x: np.ndarray) -> np.ndarray:
        spec = self.spec
        with torch.no_grad():
            xt = torch.as_tensor(x, dtype=torch.float64).unsqueeze(0)
            phi = spec.features(xt)[:, spec.policy_inputs]
            u = squash(self.policy(phi), torch.tensor(spec.u_max, dtype=torch.float64))
        return u[0].numpy()

    def _play(
        self, random: bool, rng: np.random.Generator, frames: list[np.ndarray] | None = None
    ) -> Episode:
        """One trial's episode from a start drawn with ``rng``: the policy (or uniform
        random actions, drawn with ``rng``) for the horizon; ``frames`` collects the renders."""
        spec = self.spec
        x = self._reset_env(rng)
        states, actions, rewards, env_return, terminated = [x], [], [], 0.0, False
        u_max = np.asarray(spec.u_max)
        for _ in range(spec.horizon):
            u = rng.uniform(-u_max, u_max) if random else self._act(x)
            _, reward, terminated, truncated, _ = self.env.step(u.astype(np.float32))
            x = self._state()
            states.append(x)
            actions.append(np.asarray(u, dtype=np.float64))
            rewards.append(float(reward))
            env_return += float(reward)
            if frames is not None:
                frames.append(self.env.render())  # type: ignore[arg-type]
            if terminated:
                break
        return Episode(np.array(states), np.array(rewards), bool(terminated), env_return, np.array(actions))

    def play_episodes(self, episodes: int, seed: int | None = None) -> Iterator[Episode]:
        """``episodes`` trials of the policy as it stands, each played as the iterator is
        advanced; nothing is added to the data.

        Their starts are drawn from the task's start distribution with the seeds ``seed,
        seed + 1, ...`` (``10 000 + 100 x`` the run's seed by default). Each episode's
        ``observations`` are the states PILCO controls (e.g. the pendulum's angle and
        velocity), ``(T + 1, state_dim)``.
        """
        start = 10_000 + 100 * self.config.seed if seed is None else seed
        return (self._play(False, np.random.default_rng(start + i)) for i in range(episodes))

    def rollout(self, random: bool) -> dict[str, Any]:
        """One real trial: the policy (or uniform random actions) for the horizon."""
        spec = self.spec
        record = self.videos is not None and self.videos.wants(self.trial)
        frames: list[np.ndarray] | None = [] if record else None
        episode = self._play(random, self.rng, frames)
        if frames is not None and self.videos is not None:
            label = f"PILCO trial {self.trial}" + (" (random actions)" if random else "")
            rewards = list(episode.rewards)
            self.videos.save(f"trial-{self.trial:03d}", frames, rewards, label, env_fps(self.env))
        xs, us = episode.observations, episode.actions.reshape(len(episode.rewards), -1)
        env_return = episode.total
        feats = spec.features(torch.as_tensor(xs[:-1]))[:, spec.dyn_inputs].numpy()
        self.inputs.append(np.concatenate([feats, us], axis=1))
        self.targets.append(xs[1:] - xs[:-1])
        costs = spec.cost(torch.as_tensor(xs[1:])).numpy()
        return dict(states=xs, actions=us, costs=costs, env_return=env_return)

    def expected_cost(self) -> Tensor:
        """The policy's expected total cost over the horizon, differentiable."""
        return predict_trajectory(self.policy, self.gp, self.spec)[2].sum()

    def optimise_policy(self) -> float:
        """L-BFGS on the expected cost (plus restarts from random policies); returns it."""
        best_state, best = None, math.inf
        for r in range(self.config.restarts + 1):
            if r > 0:
                self.policy = self._new_policy(self.config.seed * 1000 + self.trial * 10 + r)
            opt = torch.optim.LBFGS(
                self.policy.parameters(), max_iter=self.config.opt_iterations, line_search_fn="strong_wolfe"
            )
            opt.step(self._closure(opt))
            with torch.no_grad():
                j = float(self.expected_cost())
            if math.isfinite(j) and j < best:
                best, best_state = j, {k: v.clone() for k, v in self.policy.state_dict().items()}
        if best_state is not None:
            self.policy.load_state_dict(best_state)
        return best

    def _closure(self, opt: torch.optim.Optimizer) -> Any:
        def closure() -> Tensor:
            opt.zero_grad()
            j = self.expected_cost()
            j.backward()
            return j

        return closure

    # ------------------------------------------------------------- persistence
    def checkpoint_state(self, folder: Path) -> dict[str, Any]:
        return dict(
            inputs=self.inputs,
            targets=self.targets,
            records=[asdict(r) for r in self.records],
            trial=self.trial,
            wall_s=self.wall_s,
            policy=self.policy.state_dict(),
            gp=self.gp.state_dict(),
            rng=self.rng.bit_generator.state,
        )

    def restore_checkpoint(self, state: dict[str, Any], files: Any) -> None:
        self.inputs, self.targets = list(state["inputs"]), list(state["targets"])
        self.records = [TrialRecord(**r) for r in state["records"]]
        self.trial, self.wall_s = state["trial"], state["wall_s"]
        self.policy.load_state_dict(state["policy"])
        self.gp.load_state_dict(state["gp"])
        self.rng.bit_generator.state = state["rng"]

    def progress_rows(self) -> int:
        return len(self.records)  # one row per trial

    def progress_text(self) -> str:
        return f"{len(self.records)} trials"

    # ------------------------------------------------------------------- loop
    def _plot(self, trial: int, pred: tuple[Tensor, ...], real: dict[str, Any]) -> Path:
        from mbplan.plotting import plot_prediction

        means, covs, costs, cost_vars = (t.detach().numpy() for t in pred)
        return plot_prediction(
            means,
            covs,
            costs,
            cost_vars,
            real["states"],
            real["costs"],
            self.run.path / f"trial_{trial:02d}.png",
            dt=self.spec.dt,
            state_labels=self.spec.labels or None,
            title=f"PILCO {self.config.env}, trial {trial}: predicted mean ± 2σ and the real run",
        )

    def finished(self) -> bool:
        solved = self.config.stop_when_solved and any(r.solved for r in self.records)
        return self.trial > self.config.trials or solved

    def step(self) -> None:
        """One trial: the random one first, then fit, optimise, play."""
        if self.trial == 0:
            real = self.rollout(random=True)
            self.trial = 1
            self.clock()
            self._log(0, real, math.nan, 0.0, 0.0)
        else:
            self._one_trial()

    def _one_trial(self) -> None:
        t0 = time.perf_counter()
        report = self.gp.fit(np.concatenate(self.inputs), np.concatenate(self.targets))
        gp_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        self.optimise_policy()
        opt_s = time.perf_counter() - t0
        with torch.no_grad():
            pred = predict_trajectory(self.policy, self.gp, self.spec)
        real = self.rollout(random=False)
        trial = self.trial
        self._plot(trial, pred, real)
        self.trial += 1
        self.clock()
        rec = self._log(trial, real, float(pred[2].sum()), gp_s, opt_s, report.sparse, report.num_points)
        rec.extra["gp"] = asdict(report)

    def _log(
        self,
        trial: int,
        real: dict[str, Any],
        predicted: float,
        gp_s: float,
        opt_s: float,
        sparse: bool = False,
        num_points: int = 0,
    ) -> TrialRecord:
        costs = real["costs"]
        last = int(round(1.0 / self.spec.dt))
        last_cost = float(np.mean(costs[-last:]))
        rec = TrialRecord(
            trial=trial,
            predicted_cost=predicted,
            actual_cost=float(np.sum(costs)),
            last_second_cost=last_cost,
            solved=bool(trial > 0 and last_cost < 0.1),
            gp_s=gp_s,
            opt_s=opt_s,
            env_return=real["env_return"],
            num_points=num_points,
            sparse=sparse,
        )
        self.records.append(rec)
        row = {k: v for k, v in asdict(rec).items() if k != "extra"}
        row["wall_s"] = self.wall_s
        kind = "random" if trial == 0 else f"GP {gp_s:.1f} s, policy {opt_s:.1f} s"
        line = (f"trial {trial:2d} ({kind}): cost {rec.actual_cost:6.2f} (predicted {predicted:6.2f}), "
                f"last second {last_cost:.3f}{'  SOLVED' if rec.solved else ''}")  # fmt: skip
        self.log(row, line=line)
        return rec

    def summary(self) -> dict[str, Any]:
        solved = [r.trial for r in self.records if r.solved]
        spec = self.spec
        summary = dict(
            solved=bool(solved),
            trials_to_solve=solved[0] if solved else None,
            experience_s=(solved[0] + 1 if solved else len(self.records)) * spec.horizon * spec.dt,
            total_experience_s=len(self.records) * spec.horizon * spec.dt,
            wall_s=self.wall_s,
            trial_costs=[r.actual_cost for r in self.records],
            predicted_costs=[r.predicted_cost for r in self.records],
            last_second_costs=[r.last_second_cost for r in self.records],
            gp_s=[r.gp_s for r in self.records],
            opt_s=[r.opt_s for r in self.records],
            trials=len(self.records) - 1,
        )
        return summary
