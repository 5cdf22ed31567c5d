"""Model predictive control: plan H steps from the measured state, act, shift, replan.

At every step (or every ``replan_every`` steps) the planner minimises the H-step cost
from the state just measured, the first action is executed, and the rest of the plan,
shifted by one and padded at the tail, is the next warm start. Because each plan starts
from a fresh measurement, MPC is feedback control even though each plan is open-loop.
``open_loop=True`` plans once and plays that plan out blindly, for comparison.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import numpy as np
import torch
from torch import Tensor

from mbplan.models.base import DynamicsModel, SequenceModel
from mbplan.planners.base import Planner
from mbplan.rollout import Rollout, RolloutCost, SequenceRolloutCost, TrajectorySampler
from mbplan.types import Dynamics, IterationStats, PlanResult, StepCost, TerminalCost, Termination, as_tensor


def rollout_for(
    model: Dynamics | DynamicsModel | SequenceModel,
    cost: StepCost,
    *,
    terminal_cost: TerminalCost | None = None,
    terminated: Termination | None = None,
    **options: Any,
) -> Rollout:
    """The rollout a model calls for: trajectory sampling for a learned
    :class:`~mbplan.models.base.DynamicsModel`, whole-sequence rollouts for a
    :class:`~mbplan.models.base.SequenceModel`, step-by-step for any other callable.

    Args:
        model: the model.
        cost: step cost ``c(state, action, next_state) -> (B,)``.
        terminal_cost: optional ``V(x_H) -> (B,)``.
        terminated: optional ``done(next_state) -> (B,) bool``.
        **options: the rollout's own keyword arguments.

    Raises:
        TypeError: an option the rollout does not take, or a model that is not callable.
    """
    ends: dict[str, Any] = dict(terminal_cost=terminal_cost, terminated=terminated)
    if isinstance(model, DynamicsModel):
        return TrajectorySampler(model, cost, **ends, **options)
    if isinstance(model, SequenceModel):
        return SequenceRolloutCost(model, cost, **ends, **options)
    if not callable(model):
        raise TypeError(
            f"a model is a callable f(state, action), a DynamicsModel or a SequenceModel; got {model!r}"
        )
    return RolloutCost(model, cost, **ends, **options)


def _check_horizon_and_pad(horizon: int, pad: str) -> None:
    if int(horizon) < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    if pad not in ("last", "center"):
        raise ValueError(f"pad must be 'last' or 'center', got {pad!r}")


def shifted(plans: Tensor, pad: str, center: Tensor) -> Tensor:
    """Plans ``(..., H, nu)`` shifted one step on, the tail filled with the ``"last"``
    action or the ``center`` ``(nu,)`` of the bounds: the next warm start."""
    tail = plans[..., -1:, :] if pad == "last" else center.expand(*plans.shape[:-2], 1, center.shape[-1])
    return torch.cat([plans[..., 1:, :], tail], dim=-2)


def step_trace(
    stats: list[IterationStats | None], shares: list[float | None] | None = None
) -> dict[str, np.ndarray]:
    """An episode's per-step planner figures, ``(T,)`` each, NaN where no plan was made
    (``stats``: each step's last iteration; ``shares``: each plan's proposal share)."""
    nan = math.nan
    out = {
        "plan_best_cost": np.array([s.best_cost if s else nan for s in stats], dtype=np.float64),
        "plan_mean_cost": np.array([s.mean_cost if s else nan for s in stats], dtype=np.float64),
    }
    if any(s is not None and s.ess is not None for s in stats):
        out["plan_ess"] = np.array(
            [s.ess if s and s.ess is not None else nan for s in stats], dtype=np.float64
        )
    if shares is not None and any(s is not None for s in shares):
        out["plan_proposal_share"] = np.array([s if s is not None else nan for s in shares], dtype=np.float64)
    return out


_Init = TypeVar("_Init", bound=Callable[..., None])
_LEGACY_KEYWORDS = ("terminal_cost", "terminated", "compile", "num_particles", "propagation", "risk", "seed")


def _accepts_the_model_form(init: _Init) -> _Init:
    """Let ``MPC(model, cost, planner, horizon, ...)``, mbplan 0.1's form, still build an MPC.

    It warns (``DeprecationWarning``) and builds what :meth:`MPC.for_model` builds from the
    same arguments; the form goes in mbplan 0.3.
    """

    @functools.wraps(init)
    def init_or_model_form(self: MPC, *args: Any, **kwargs: Any) -> None:
        first = args[0] if args else kwargs.get("rollout", kwargs.get("model"))
        if first is None or isinstance(first, Rollout) or "rollout" in kwargs:
            init(self, *args, **kwargs)
            return
        names = ("model", "cost", "planner", "horizon")
        if len(args) > len(names):
            raise TypeError(f"MPC(model, cost, planner, horizon) takes 4 arguments, got {len(args)}")
        given = dict(zip(names, args, strict=False))
        for name in names:
            if name in kwargs and name in given:
                raise TypeError(f"MPC() got multiple values for argument {name!r}")
        given.update({name: kwargs[name] for name in names if name in kwargs})
        if not isinstance(given.get("planner"), Planner) or "cost" not in given or "horizon" not in given:
            init(self, *args, **kwargs)  # neither form: MPC's own error names what it takes
            return
        kwargs = {k: v for k, v in kwargs.items() if k not in names}
        warnings.warn(
            "MPC(model, cost, planner, horizon, ...) is deprecated and goes in mbplan 0.3: use "
            "MPC.for_model(model, cost, planner, horizon, ...), or MPC(rollout, planner, horizon)",
            DeprecationWarning,
            stacklevel=2,
        )
        options = {k: kwargs.pop(k) for k in _LEGACY_KEYWORDS if k in kwargs}
        terminal_cost = options.pop("terminal_cost", None)
        terminated = options.pop("terminated", None)
        # 0.1 took every rollout's options and used those of the model's kind: so here.
        learned = isinstance(given["model"], DynamicsModel)
        options = {k: v for k, v in options.items() if (k != "compile") == learned}
        rollout = rollout_for(
            given["model"], given["cost"], terminal_cost=terminal_cost, terminated=terminated, **options
        )
        init(self, rollout, given["planner"], given["horizon"], **kwargs)

    return init_or_model_form  # type: ignore[return-value]


class MPC:
    """Receding-horizon controller around any planner and any rollout.

    Args:
        rollout: how a candidate sequence is scored from the measured state (a
            :class:`~mbplan.rollout.Rollout`: :class:`~mbplan.rollout.RolloutCost` for
            known dynamics, :class:`~mbplan.rollout.TrajectorySampler` for a learned
            ensemble, :class:`~mbplan.rollout.SequenceRolloutCost` for a simulator).
            :meth:`for_model` picks one from a model.
        planner: any :class:`~mbplan.planners.base.Planner`; it owns the action bounds.
        horizon: H, steps planned ahead.
        replan_every: replan once every this many steps, executing the stored plan
            in between.
        open_loop: plan once after :meth:`reset` and play the plan out without
            replanning; past the horizon the pad action is returned.
        pad: how the shifted plan's tail is filled: repeat the ``"last"`` action or
            use the ``"center"`` of the bounds.
        proposals: optional ``proposals(state (nx,), horizon) -> (M, H, nu)``, extra
            candidate sequences handed to every plan (e.g. a policy rolled through the
            model: :func:`mbplan.value.policy_proposals`); they are scored beside the
            planner's samples and can win (:meth:`trace` reports their share).
    """

    @_accepts_the_model_form
    def __init__(
        self,
        rollout: Rollout,
        planner: Planner,
        horizon: int,
        *,
        replan_every: int = 1,
        open_loop: bool = False,
        pad: Literal["last", "center"] = "last",
        proposals: Callable[[Tensor, int], Tensor] | None = None,
    ) -> None:
        if not isinstance(rollout, Rollout):
            raise TypeError(
                f"MPC takes a Rollout (RolloutCost, TrajectorySampler, SequenceRolloutCost), got "
                f"{type(rollout).__name__}; through a model: MPC.for_model(model, cost, planner, horizon)"
            )
        _check_horizon_and_pad(horizon, pad)
        if int(replan_every) < 1:
            raise ValueError(f"replan_every must be at least 1, got {replan_every}")
        self.rollout = rollout
        self.planner = planner
        self.horizon = int(horizon)
        self.replan_every = int(replan_every)
        self.open_loop = open_loop
        self.pad = pad
        self.proposals = proposals
        self.last_result: PlanResult | None = None
        self.plan_ms: list[float] = []
        self.step_stats: list[IterationStats | None] = []
        self.step_shares: list[float | None] = []
        self._plan: Tensor | None = None
        self._since_plan = 0

    @classmethod
    def for_model(
        cls,
        model: Dynamics | DynamicsModel | SequenceModel,
        cost: StepCost,
        planner: Planner,
        horizon: int,
        *,
        terminal_cost: TerminalCost | None = None,
        terminated: Termination | None = None,
        replan_every: int = 1,
        open_loop: bool = False,
        pad: Literal["last", "center"] = "last",
        proposals: Callable[[Tensor, int], Tensor] | None = None,
        **options: Any,
    ) -> MPC:
        """MPC through a model, with the rollout that model calls for (:func:`rollout_for`).

        Args:
            model: known dynamics ``f(state (B, nx), action (B, nu)) -> (B, nx)``, a
                learned :class:`~mbplan.models.base.DynamicsModel`, or a
                :class:`~mbplan.models.base.SequenceModel` such as the MuJoCo simulator.
            cost: step cost ``c(state, action, next_state) -> (B,)``.
            planner: as for :class:`MPC`.
            horizon: as for :class:`MPC`.
            replan_every: as for :class:`MPC`.
            open_loop: as for :class:`MPC`.
            pad: as for :class:`MPC`.
            proposals: as for :class:`MPC`.
            terminal_cost: optional ``V(x_H) -> (B,)``.
            terminated: optional ``done(next_state) -> (B,) bool``.
            **options: the chosen rollout's own options (``compile`` for known dynamics;
                ``num_particles``, ``propagation``, ``risk``, ``seed`` for a learned model;
                ``discount`` for all).

        Raises:
            TypeError: an option the chosen rollout does not take.
        """
        rollout = rollout_for(model, cost, terminal_cost=terminal_cost, terminated=terminated, **options)
        return cls(
            rollout,
            planner,
            horizon,
            replan_every=replan_every,
            open_loop=open_loop,
            pad=pad,
            proposals=proposals,
        )

    def trace(self) -> dict[str, np.ndarray]:
        """This episode's per-step planner figures, ``(T,)`` each, NaN where no plan was made.

        ``plan_best_cost`` and ``plan_mean_cost`` are the best and the mean sampled cost
        of each plan's last iteration; ``plan_ess`` is MPPI's effective sample size
        (NaN for the other planners); with proposals, ``plan_proposal_share`` is how
        much of each plan came from them (:attr:`~mbplan.types.PlanResult.proposal_share`).
        """
        return step_trace(self.step_stats, self.step_shares)

    def reset(self) -> None:
        """Start a new episode: forget the plan, the warm start and the planner's memory."""
        self._plan = None
        self._since_plan = 0
        self.last_result = None
        self.plan_ms = []
        self.step_stats = []
        self.step_shares = []
        self.planner.reset()

    @property
    def plan(self) -> Tensor | None:
        """``(H, nu)`` the current (already shifted) plan, or None before the first act."""
        return self._plan

    def _needs_plan(self) -> bool:
        if self._plan is None:
            return True
        return not self.open_loop and self._since_plan % self.replan_every == 0

    def act(self, state: Any) -> Any:
        """Plan if due, return the first action, shift the plan by one step.

        Args:
            state: ``(nx,)`` measured state (tensor or array).

        Returns:
            ``(nu,)`` action, a numpy array when ``state`` was one, else a tensor.

        Raises:
            ValueError: a batch of states ``(B, nx)`` (:class:`BatchMPC` plans those).
        """
        planner = self.planner
        dtype = self.rollout.state_dtype or planner.dtype
        x = as_tensor(state, device=planner.device, dtype=dtype, name="state")
        if x.ndim > 1 and sorted(x.shape)[-2] > 1:  # (B, nx): not one state flattened
            raise ValueError(
                f"MPC.act takes one measured state (nx,), got {tuple(x.shape)}; many states at once: "
                "BatchMPC(rollout, planner, horizon).act(states (B, nx))"
            )
        x = x.reshape(-1)
        if self._needs_plan():
            t0 = time.perf_counter()
            extra = self.proposals(x, self.horizon) if self.proposals is not None else None
            result = planner.plan(
                self.rollout.objective(x), warm_start=self._plan, horizon=self.horizon, proposals=extra
            )
            if planner.device.type == "cuda":
                torch.cuda.synchronize(planner.device)
            self.plan_ms.append((time.perf_counter() - t0) * 1e3)
            self.last_result = result
            self._plan = result.actions
            self._since_plan = 0
            self.step_stats.append(result.iterations[-1] if result.iterations else None)
            self.step_shares.append(result.proposal_share)
        else:
            self.step_stats.append(None)
            self.step_shares.append(None)
        assert self._plan is not None
        action = self._plan[0].clone()
        self._plan = shifted(self._plan, self.pad, planner.center)
        self._since_plan += 1
        planner.advance(1)
        if isinstance(state, np.ndarray):
            return action.detach().cpu().numpy().astype(np.float32)
        return action


class BatchMPC:
    """MPC for ``B`` systems at once: one :meth:`~mbplan.planners.base.Planner.plan_batch`
    call per step plans every system from its own measured state.

    Each system keeps its own warm start (its shifted plan), forgotten by :meth:`reset`
    when its episode ends, and its own generator in the planner, so system ``b`` is
    controlled as an :class:`MPC` of its own would control it with a planner seeded
    with the planner's seed + ``7919 b`` (:data:`~mbplan.types.STATE_SEED_STRIDE`).
    It replans every step.

    Args:
        rollout: a :class:`~mbplan.rollout.RolloutCost` (known dynamics) or a
            :class:`~mbplan.rollout.TrajectorySampler` (a learned ensemble, each system's
            particles drawn from its own generator) or a
            :class:`~mbplan.rollout.SequenceRolloutCost` over the MuJoCo simulator (each
            system's physics state), whose batched call rolls all ``B x N`` candidates
            (times the particles) at once.
        planner: a planner that plans batches (:func:`~mbplan.planners.batch_planners`).
        horizon: H.
        pad: how each shifted plan's tail is filled, as for :class:`MPC`.
        proposals: optional ``proposals(states (B, nx), horizon) -> (B, M, H, nu)``, each
            system's extra candidate sequences, scored beside its own samples only (as
            :class:`MPC`'s ``proposals`` for one system). :func:`mbplan.value.policy_proposals`
            makes one, each system's policy noise drawn from its own generator, which
            :meth:`reseed` seeds too.
        seed_offsets: what :meth:`reseed` adds to a system's seed for its trajectory
            sampling's and its proposals' generators (``(0, 0)``: the seed itself, as
            an :class:`MPC` whose parts were all given that seed).

    Raises:
        ValueError: a planner or rollout that plans one state at a time (named).
    """

    def __init__(
        self,
        rollout: Rollout,
        planner: Planner,
        horizon: int,
        *,
        pad: Literal["last", "center"] = "last",
        proposals: Callable[[Tensor, int], Tensor] | None = None,
        seed_offsets: tuple[int, int] = (1, 2),
    ) -> None:
        if not planner.plans_batches():
            raise ValueError(
                f"planner {type(planner).__name__} plans one state at a time; many states at once take "
                "a planner with a _search (mbplan.planners.batch_planners())"
            )
        if not isinstance(rollout, RolloutCost | TrajectorySampler | SequenceRolloutCost):
            raise ValueError(
                "many states at once are planned through known dynamics (RolloutCost), a learned ensemble "
                f"(TrajectorySampler) or a simulator (SequenceRolloutCost), not {type(rollout).__name__}"
            )
        _check_horizon_and_pad(horizon, pad)
        self.rollout, self.planner, self.horizon, self.pad = rollout, planner, int(horizon), pad
        self.proposals = proposals
        self.seed_offsets = (int(seed_offsets[0]), int(seed_offsets[1]))
        self.plan_ms: list[float] = []
        self.last_result: Any = None
        self._plans: list[Tensor | None] = []

    def reset(self, systems: Any = None) -> None:
        """Forget the plans of ``systems`` (indices; every system when None): their
        episodes start again, and their next plans start from no warm start."""
        if systems is None:
            self._plans = [None] * len(self._plans)
            self.plan_ms = []
            self.planner.reset()
            return
        which = [
            int(b) for b in np.atleast_1d(np.asarray(systems, dtype=np.int64)) if 0 <= b < len(self._plans)
        ]
        for b in which:
            self._plans[b] = None
        self.planner.reset_states(which)  # e.g. CEM's elites kept for them

    def reseed(self, system: int, seed: int) -> None:
        """Seed ``system``'s generators: the planner's with ``seed``, and the trajectory
        sampling's and the proposals' where they draw with ``seed`` plus
        :attr:`seed_offsets`: what it draws from now on depends on ``seed`` alone, not on
        what it or the batch drew before (``mbplan eval --num-envs`` seeds each episode so).

        Args:
            system: the system's index in the batch.
            seed: the seed.
        """
        seed = int(seed)
        self.planner.state_generators(system + 1)[system].manual_seed(seed)
        if isinstance(self.rollout, TrajectorySampler):
            self.rollout.state_generators(system + 1)[system].manual_seed(seed + self.seed_offsets[0])
        gens = getattr(self.proposals, "state_generators", None)
        if gens is not None:
            gens(system + 1)[system].manual_seed(seed + self.seed_offsets[1])

    def act(self, states: Any) -> Any:
        """Plan every system and return each one's first action, each plan shifted by one step.

        Args:
            states: ``(B, nx)`` measured states (tensor or array).

        Returns:
            ``(B, nu)`` actions, a numpy array when ``states`` was one, else a tensor.
        """
        planner = self.planner
        dtype = self.rollout.state_dtype or planner.dtype  # MuJoCo's physics states: float64, as MPC's
        x = as_tensor(states, device=planner.device, dtype=dtype, name="states")
        if x.ndim != 2:
            raise ValueError(f"states must have shape (B, nx), got {tuple(x.shape)}")
        b = x.shape[0]
        if len(self._plans) != b:
            self._plans = [None] * b
        t0 = time.perf_counter()
        extra = self.proposals(x, self.horizon) if self.proposals is not None else None
        result = planner.plan_batch(
            lambda a: self.rollout(x, a), list(self._plans), horizon=self.horizon, proposals=extra
        )
        if planner.device.type == "cuda":
            torch.cuda.synchronize(planner.device)
        self.plan_ms.append((time.perf_counter() - t0) * 1e3)
        self.last_result = result
        plans = result.actions
        self._plans = list(shifted(plans, self.pad, planner.center).unbind(0))
        planner.advance(1)  # every system executed one step of its plan
        action = plans[:, 0].clone()
        if isinstance(states, np.ndarray):
            return action.detach().cpu().numpy().astype(np.float32)
        return action
