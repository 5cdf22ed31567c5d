"""The planner interface: minimise ``objective(actions (N, H, nu)) -> (N,)`` in a box.

Many states at once: :meth:`Planner.plan_batch` plans for ``B`` measured states in one
call, with an objective ``(B, N, H, nu) -> (B, N)`` (one rollout of all ``B x N``
candidates) and warm starts ``(B, H, nu)``. Each state's search is the unbatched one, run
by the same code (a planner's :meth:`Planner._search`, which yields its samples and is
sent their costs), with its own generator: state 0 draws from the planner's generator,
state ``b`` from one seeded with the planner's seed + ``7919 b``. So a batch of one is the
unbatched call bit for bit, and a state's plan never depends on the other states' values.
A state's costs come from the batched rollout, which matches the unbatched one to float
rounding: a vectorised ``cos`` or ``atan2`` can round a row's last bit by where the row
falls in the batch (exact where each state's ``N`` rows fill whole SIMD vectors).

A planner never sees a model, only an objective. Bounds live here and only here:
every sample a planner hands to the objective, and every plan it returns, is inside
``[low, high]``. Internally samples are kept time-major ``(H, N, nu)`` and contiguous,
and the objective receives the batch-first ``(N, H, nu)`` *view* of that buffer, so a
rollout that walks time step by step reads contiguous ``(N, nu)`` slices for free.
"""

from __future__ import annotations

import math
from abc import ABC
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mbplan.types import IterationStats, Objective, PlanningError, PlanResult, all_finite, state_generators

#: A planner's search for one state: yields time-major samples ``(H, N, nu)``, is sent
#: their ``(N,)`` costs (invalid ones as ``inf``), returns the :class:`PlanResult`.
Search = Generator[Tensor, Tensor, PlanResult]
#: The searches of a batch: yields ``(B, H, N, nu)`` samples, is sent ``(B, N)`` costs,
#: returns each state's :class:`PlanResult`.
BatchSearch = Generator[Tensor, Tensor, list[PlanResult]]
#: ``slot(n) -> (H, n, nu)``: the memory a state's samples may be drawn into.
Slot = Callable[[int], Tensor]


@dataclass
class BatchPlanResult:
    """What :meth:`Planner.plan_batch` returns for ``B`` states.

    Attributes:
        actions: ``(B, H, nu)`` each state's chosen sequence, inside the bounds.
        cost: ``(B,)`` each state's :attr:`PlanResult.cost`.
        states: each state's own :class:`PlanResult` (its mean, std, per-iteration
            statistics), as the unbatched call returns it.
    """

    actions: Tensor
    cost: Tensor
    states: list[PlanResult]


def make_generator(
    seed: int | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Generator:
    """Return ``generator`` if given, else a fresh one on ``device`` seeded with ``seed``.

    A ``None`` seed draws one from the OS, so two unseeded planners differ; the global
    torch RNG is never touched.
    """
    if generator is not None:
        return generator
    g = torch.Generator(device=device)
    if seed is None:
        g.seed()
    else:
        g.manual_seed(int(seed))
    return g


class Planner(ABC):  # noqa: B024 - a planner implements _search (or _plan)
    """Base class of the sampling planners.

    Args:
        low: ``(nu,)`` lower action bounds.
        high: ``(nu,)`` upper action bounds.
        discrete: actions are integers in ``[low, high]`` (inclusive), as in a
            Gymnasium ``Discrete`` space.
        seed: seed of the planner's own generator (ignored when ``generator`` is given).
        generator: an explicit ``torch.Generator`` on ``device``.
        device: where samples live.
        dtype: floating dtype of samples and costs.
        keep_nominal: score the warm start (the shifted previous plan, the "nominal")
            beside the new plan and keep whichever costs less, as MuJoCo MPC's
            predictive sampling does. With a deterministic objective a replan then
            never scores worse than the plan it replaces. Costs one extra objective
            call of two sequences per plan.
    """

    def __init__(
        self,
        low: Any,
        high: Any,
        *,
        discrete: bool = False,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        keep_nominal: bool = False,
    ) -> None:
        if type(self)._search is Planner._search and type(self)._plan is Planner._plan:
            name = type(self).__name__
            raise TypeError(f"Can't instantiate abstract class {name}: implement _search or _plan")
        self.keep_nominal = bool(keep_nominal)
        self.device = torch.device(device)
        self.dtype = dtype
        low_t = torch.as_tensor(np.asarray(low, dtype=np.float64), dtype=dtype).reshape(-1)
        high_t = torch.as_tensor(np.asarray(high, dtype=np.float64), dtype=dtype).reshape(-1)
        if low_t.shape != high_t.shape:
            raise ValueError(
                f"action bounds differ in shape: low {tuple(low_t.shape)}, high {tuple(high_t.shape)}"
            )
        if low_t.numel() == 0:
            raise ValueError("action bounds are empty: nu must be at least 1")
        if not (torch.isfinite(low_t).all() and torch.isfinite(high_t).all()):
            raise ValueError(
                f"action bounds must be finite, got low={low_t.tolist()}, high={high_t.tolist()}"
            )
        bad = (high_t < low_t) if discrete else (high_t <= low_t)
        if bad.any():
            dims = torch.nonzero(bad).flatten().tolist()
            raise ValueError(
                f"inverted action bounds in dimension(s) {dims}: low={low_t.tolist()}, high={high_t.tolist()}"
            )
        self.low = low_t.to(self.device)
        self.high = high_t.to(self.device)
        # made once: a small plan spends its time on per-op overhead, not arithmetic
        self._center = (self.low + self.high) / 2
        self._span = self.high - self.low
        # Clamping to Python scalars is ~10x faster than to broadcast (nu,) tensors on a
        # CPU, so keep scalars when every dimension shares its bounds.
        uniform = bool((low_t == low_t[0]).all() and (high_t == high_t[0]).all())
        self._scalar_bounds = (float(low_t[0]), float(high_t[0])) if uniform else None
        self.discrete = discrete
        self.generator = make_generator(seed, generator, self.device)
        self._state_generators: list[torch.Generator] = [self.generator]  # a batch's, state 0 first
        self._batch_buffer: _BatchBuffer | None = None
        self._proposals: Tensor | None = None  # time-major, set for the length of one plan()
        # plan_batch's, one per state; _search_batch sets _proposals to a state's own
        # before it advances that state's search (the searches run one at a time)
        self._batch_proposals: list[Tensor] | None = None

    @classmethod
    def from_space(cls, space: Any, **kwargs: Any) -> Planner:
        """Build a planner whose bounds are those of a Gymnasium ``Box`` or ``Discrete``.

        Args:
            space: ``gymnasium.spaces.Box`` (1-D) or ``gymnasium.spaces.Discrete``.
            **kwargs: the planner's other constructor arguments.
        """
        from gymnasium import spaces

        if isinstance(space, spaces.Box):
            if len(space.shape) != 1:
                raise ValueError(f"only 1-D Box action spaces are supported, got {space.shape}")
            return cls(space.low, space.high, **kwargs)
        if isinstance(space, spaces.Discrete):
            start = int(space.start)
            return cls([start], [start + int(space.n) - 1], discrete=True, **kwargs)
        raise TypeError(f"unsupported action space {space!r}: expected Box or Discrete")

    @classmethod
    def from_settings(
        cls,
        space: Any,
        *,
        samples: int,
        iterations: int | None = None,
        noise_std: float | None = None,
        temperature: float = 1.0,
        elite_fraction: float = 0.1,
        seed: int | None = None,
        device: str = "cpu",
        keep_nominal: bool = False,
    ) -> Planner:
        """Build from the settings every planner is named by on the command line and in the
        agents' configs; each planner takes the ones it has and ignores the rest.

        Args:
            space: the env's Gymnasium action space (gives the bounds).
            samples: N per iteration (the first iteration for iCEM).
            iterations: refits per plan (None: the planner's own default).
            noise_std: CEM's initial std or MPPI's noise std (None: a quarter of the range).
            temperature: MPPI's lambda.
            elite_fraction: CEM's and iCEM's K / N.
            seed: the planner's generator seed.
            device: ``"cpu"`` or ``"cuda"``.
            keep_nominal: keep the warm start when it beats the new plan.
        """
        own = cls.own_settings(
            iterations=iterations, noise_std=noise_std, temperature=temperature, elite_fraction=elite_fraction
        )
        return cls.from_space(
            space, num_samples=samples, seed=seed, device=device, keep_nominal=keep_nominal, **own
        )

    @classmethod
    def own_settings(
        cls, *, iterations: int | None, noise_std: float | None, temperature: float, elite_fraction: float
    ) -> dict[str, Any]:
        """The constructor arguments this planner takes of the shared settings of
        :meth:`from_settings` (random shooting: none)."""
        return {}

    @property
    def nu(self) -> int:
        """Action dimension."""
        return int(self.low.numel())

    @property
    def center(self) -> Tensor:
        """``(nu,)`` the middle of the bounds: the default mean and tail padding."""
        return self._center

    def reset(self) -> None:  # noqa: B027 - optional hook, most planners keep no memory
        """Forget anything kept between calls (start of an episode)."""

    def advance(self, steps: int = 1) -> None:  # noqa: B027 - optional hook
        """Tell the planner that ``steps`` actions were executed since the last plan."""

    def plan(
        self,
        objective: Objective,
        warm_start: Tensor | None = None,
        *,
        horizon: int | None = None,
        return_samples: bool = False,
        proposals: Tensor | None = None,
    ) -> PlanResult:
        """Minimise ``objective`` over action sequences within the bounds.

        Args:
            objective: maps ``(N, H, nu)`` actions to ``(N,)`` costs; it is called under
                ``torch.inference_mode`` (a sampling planner never differentiates it).
            warm_start: ``(H, nu)`` initial mean (e.g. the shifted previous plan).
            horizon: ``H``; needed when ``warm_start`` is None.
            return_samples: keep every sampled sequence and its cost in the result.
            proposals: ``(M, H, nu)`` extra candidate sequences (e.g. a policy rolled
                through the model, as TD-MPC and LOOP do), clipped into the bounds and
                scored beside the planner's own samples in every iteration, so they can
                win: they enter CEM's elites, MPPI's weights and random shooting's best.

        Returns:
            The chosen plan and diagnostics.

        Raises:
            ValueError: on a warm start of the wrong shape or a missing horizon.
            PlanningError: if every candidate of an iteration has a NaN or inf cost.
        """
        if warm_start is None:
            if horizon is None or int(horizon) < 1:
                raise ValueError(f"horizon must be a positive int when no warm start, got {horizon}")
            h = int(horizon)
        else:
            warm_start = self._check_warm(warm_start, horizon)
            h = warm_start.shape[0]
        self._proposals = self._check_proposals(proposals, h)
        rec = _Recorder(return_samples)
        # No sampling planner differentiates its objective, and eager torch pays autograd's
        # bookkeeping on every operation of the rollout: inference mode drops it (eager
        # MPPI, N 8192, H 40: 1.32x -> 1.50x pytorch_mppi's rate; BENCHMARKS.md, item 3).
        with torch.inference_mode():
            try:
                result = self._plan(objective, warm_start, h, rec)
            finally:
                self._proposals = None
            result.samples, result.sample_costs = rec.samples, rec.costs
            if self.keep_nominal and warm_start is not None:
                self._keep_nominal(objective, warm_start, result)
        return _outside_inference(result)

    def _check_proposals(self, proposals: Tensor | None, horizon: int) -> Tensor | None:
        """Time-major ``(H, M, nu)`` clipped proposals, or None; a bad one is refused by name."""
        return None if proposals is None else self._checked_proposals(proposals, horizon)

    def _checked_proposals(self, proposals: Tensor, horizon: int) -> Tensor:
        """:meth:`_check_proposals` of proposals that are given."""
        p = torch.as_tensor(proposals, device=self.device, dtype=self.dtype)
        if p.ndim != 3 or p.shape[1] != horizon or p.shape[2] != self.nu or p.shape[0] < 1:
            raise ValueError(
                f"proposals must have shape (M >= 1, H={horizon}, nu={self.nu}), got {tuple(p.shape)}"
            )
        if not all_finite(p):
            raise ValueError("proposals hold NaN or inf")
        p = self.clip(p)
        if self.discrete:
            p = torch.round(p)
        return p.transpose(0, 1).contiguous()

    def _check_batch_proposals(
        self, proposals: Tensor | None, batch: int, horizon: int
    ) -> list[Tensor] | None:
        """Each state's time-major ``(H, M, nu)`` clipped proposals, or None."""
        if proposals is None:
            return None
        p = torch.as_tensor(proposals, device=self.device, dtype=self.dtype)
        if p.ndim != 4 or p.shape[0] != batch:
            raise ValueError(
                f"proposals of a batch must have shape (B={batch}, M, H={horizon}, nu={self.nu}), "
                f"got {tuple(p.shape)}"
            )
        return [self._checked_proposals(q, horizon) for q in p.unbind(0)]

    def with_proposals(self, samples: Tensor) -> tuple[Tensor, int]:
        """``samples (H, N, nu)`` with this plan's proposals appended as the last ``M``, and ``M``."""
        p = self._proposals
        if p is None:
            return samples, 0
        return torch.cat([samples, p], dim=1), int(p.shape[1])

    def _keep_nominal(self, objective: Objective, nominal: Tensor, result: PlanResult) -> None:
        """Replace ``result``'s plan by ``nominal`` when the nominal costs less."""
        pair = torch.stack([result.actions, nominal], dim=1)  # time-major (H, 2, nu)
        _take_nominal(result, nominal, self.evaluate(objective, pair, _Recorder(False)))

    def _plan(
        self, objective: Objective, warm_start: Tensor | None, horizon: int, rec: _Recorder
    ) -> PlanResult:
        """Planner-specific search; ``warm_start`` is already validated and clipped.

        By default :meth:`_search` driven with :meth:`evaluate`, the one search code a
        batch runs too; a planner without a :meth:`_search` overrides this.
        """
        search = self._search(warm_start, horizon, self.generator, None)
        samples = next(search)
        while True:
            try:
                samples = search.send(self.evaluate(objective, samples, rec))
            except StopIteration as done:
                return done.value

    def _search(
        self, warm_start: Tensor | None, horizon: int, generator: torch.Generator, slot: Slot | None
    ) -> Search:
        """One state's search, drawing from ``generator`` (see :data:`Search`); a planner
        that implements it plans batches (:meth:`plan_batch`). ``slot(n)``, when given,
        is where its ``(H, n, nu)`` samples may be drawn: the state's place in the batch's
        buffer, so the batch is not copied together (None: its own memory)."""
        raise NotImplementedError(f"{type(self).__name__} implements neither _search nor _plan")
        yield  # pragma: no cover - makes this a generator function

    def _search_batch(
        self,
        warm_starts: list[Tensor | None],
        horizon: int,
        generators: list[torch.Generator],
        buffer: _BatchBuffer,
    ) -> BatchSearch:
        """The searches of a batch's states, run together: yields their samples
        ``(B, H, N, nu)``, is sent their ``(B, N)`` costs, returns their results.

        By default each state's own :meth:`_search`, in lockstep, each drawing into its
        place in ``buffer``, and each seeing its own :meth:`plan_batch` proposals (set
        where :meth:`with_proposals` reads them before its search is advanced); a planner
        may override it with the same searches written across the batch (MPPI), which
        the tests hold equal to these.
        """
        searches = [
            self._state_search(i, w, horizon, g, buffer.slot(i))
            for i, (w, g) in enumerate(zip(warm_starts, generators, strict=True))
        ]
        own = self._batch_proposals
        samples = []
        for i, s in enumerate(searches):
            self._proposals = own[i] if own is not None else None  # what its with_proposals adds
            samples.append(next(s))
        while True:
            sizes = [s.shape[1] for s in samples]
            costs = yield buffer.gather(samples)
            following, results = [], []
            for i, search in enumerate(searches):  # the states run the same iterations
                self._proposals = own[i] if own is not None else None
                try:
                    following.append(search.send(costs[i, : sizes[i]]))
                except StopIteration as done:
                    results.append(done.value)
            self._proposals = None
            if results:
                return results
            samples = following

    def _state_search(
        self,
        state: int,
        warm_start: Tensor | None,
        horizon: int,
        generator: torch.Generator,
        slot: Slot | None,
    ) -> Search:
        """State ``state``'s search of a batch: :meth:`_search` (a planner that keeps memory
        between plans, as CEM its elites, keeps one per state)."""
        return self._search(warm_start, horizon, generator, slot)

    def reset_states(self, states: list[int]) -> None:  # noqa: B027 - optional hook, most keep no memory
        """Forget what these states of a batch kept between plans (their episodes start again)."""

    @classmethod
    def plans_batches(cls) -> bool:
        """Whether :meth:`plan_batch` can plan many states at once with this planner."""
        return cls._search is not Planner._search or cls._search_batch is not Planner._search_batch

    def state_generators(self, batch: int) -> list[torch.Generator]:
        """The generators of a batch's ``batch`` states: the planner's own for state 0,
        and for state ``b`` one seeded with the planner's seed + ``STATE_SEED_STRIDE b``,
        made once and kept, so each state's draws continue from plan to plan."""
        return state_generators(self._state_generators, batch)

    def plan_batch(
        self,
        objective: Any,
        warm_start: Tensor | Sequence[Tensor | None] | None = None,
        *,
        horizon: int | None = None,
        batch: int | None = None,
        proposals: Tensor | None = None,
    ) -> BatchPlanResult:
        """Minimise the objective of ``B`` states at once (see the module docstring).

        Args:
            objective: maps ``(B, N, H, nu)`` actions (state ``b``'s candidates in row
                ``b``) to ``(B, N)`` costs, called under ``torch.inference_mode``.
            warm_start: ``(B, H, nu)`` initial means (e.g. each state's shifted plan), or a
                list of one ``(H, nu)`` or None per state (a state whose episode has just
                begun has none).
            horizon: ``H``; needed when ``warm_start`` is None.
            batch: ``B``; needed when ``warm_start`` is None.
            proposals: ``(B, M, H, nu)`` each state's extra candidate sequences (e.g. the
                policy rolled from that state), handled as :meth:`plan`'s ``proposals``:
                state ``b``'s ``M`` are scored beside its own samples only.

        Returns:
            Each state's plan ``(B, H, nu)``, its cost and its own :class:`PlanResult`.

        Raises:
            ValueError: a planner that plans one state at a time, or warm starts, horizon
                or batch of the wrong shape (each named).
            PlanningError: every candidate of a state has a NaN or inf cost (the state named).
        """
        if not self.plans_batches():
            raise ValueError(
                f"{type(self).__name__} plans one state at a time; plan_batch needs a planner with a _search"
            )
        starts: list[Tensor | None]
        if isinstance(warm_start, list | tuple):  # per state: a (H, nu) warm start, or None
            starts = [None if w is None else self._check_warm(w, horizon) for w in warm_start]
            known = {w.shape[0] for w in starts if w is not None}
            if (
                len(known) > 1
                or (horizon is None and not known)
                or (batch is not None and batch != len(starts))
            ):
                raise ValueError(
                    f"per-state warm starts of {sorted(known)} steps, horizon={horizon}, batch={batch}"
                )
            b, h = len(starts), int(horizon) if horizon is not None else known.pop()
            if b < 1:
                raise ValueError("a batch needs at least one state")
        elif warm_start is None:
            if horizon is None or int(horizon) < 1 or batch is None or int(batch) < 1:
                raise ValueError(
                    f"horizon and batch must be positive ints when no warm start, got {horizon}, {batch}"
                )
            h, b = int(horizon), int(batch)
            starts = [None for _ in range(b)]
        else:
            ws = torch.as_tensor(warm_start, device=self.device, dtype=self.dtype)
            if ws.ndim != 3 or ws.shape[2] != self.nu or ws.shape[0] < 1:
                raise ValueError(f"warm_start must have shape (B, H, nu={self.nu}), got {tuple(ws.shape)}")
            other_h = horizon is not None and int(horizon) != ws.shape[1]
            if other_h or (batch is not None and int(batch) != ws.shape[0]):
                raise ValueError(
                    f"warm_start {tuple(ws.shape)} differs from horizon={horizon}, batch={batch}"
                )
            b, h = int(ws.shape[0]), int(ws.shape[1])
            starts = [self._check_warm(w, h) for w in ws.unbind(0)]
        self._batch_proposals = self._check_batch_proposals(proposals, b, h)
        with torch.inference_mode():
            if self._batch_buffer is None or self._batch_buffer.shape != (b, h, self.nu):
                self._batch_buffer = _BatchBuffer(b, h, self.nu, self.device, self.dtype)
            buffer = self._batch_buffer  # kept: a fresh 4 MB each plan costs its page faults
            try:
                search = self._search_batch(starts, h, self.state_generators(b), buffer)
                samples = next(search)
                while True:
                    try:
                        samples = search.send(self._evaluate_batch(objective, samples))
                    except StopIteration as done:
                        results: list[PlanResult] = done.value
                        break
            finally:
                self._batch_proposals, self._proposals = None, None
            if self.keep_nominal and any(w is not None for w in starts):
                self._keep_nominal_batch(objective, starts, results)
        results = [_outside_inference(r) for r in results]
        actions = torch.stack([r.actions for r in results])
        return BatchPlanResult(actions, torch.tensor([r.cost for r in results], dtype=self.dtype), results)

    def _evaluate_batch(self, objective: Any, samples: Tensor) -> Tensor:
        """Score each state's time-major samples ``(B, H, N, nu)``; returns ``(B, N)`` costs,
        NaN and inf as ``+inf``.

        Raises:
            PlanningError: a wrong shape, or a state whose candidates are all invalid.
        """
        b, h, n, nu = samples.shape
        costs = objective(samples.permute(0, 2, 1, 3))
        if not isinstance(costs, Tensor) or costs.shape != (b, n):
            got = tuple(costs.shape) if isinstance(costs, Tensor) else type(costs).__name__
            raise PlanningError(
                f"objective returned costs of shape {got}, expected ({b}, {n}) for actions (B, N, H, nu)"
            )
        costs = self._as_costs(costs)
        dead = (costs.amin(dim=1) == math.inf).nonzero().flatten().tolist()
        if dead:
            raise PlanningError(
                f"state {dead[0]} of the batch: all {n} candidate costs are NaN or inf (look for NaN "
                "states or an unbounded cost)"
            )
        return costs

    def _check_warm(self, warm: Any, horizon: int | None) -> Tensor:
        """A warm start ``(H, nu)`` (one state's), checked and clipped into the bounds.

        Raises:
            ValueError: a wrong shape, other steps than ``horizon``, or NaN or inf.
        """
        w = torch.as_tensor(warm, device=self.device, dtype=self.dtype)
        if w.ndim != 2 or w.shape[1] != self.nu:
            raise ValueError(f"warm_start must have shape (H, nu={self.nu}), got {tuple(w.shape)}")
        if horizon is not None and int(horizon) != w.shape[0]:
            raise ValueError(f"warm_start has {w.shape[0]} steps but horizon={horizon}")
        if not all_finite(w):
            raise ValueError("warm_start holds NaN or inf")
        return self.clip(w)

    def _keep_nominal_batch(
        self, objective: Any, nominal: list[Tensor | None], results: list[PlanResult]
    ) -> None:
        """Each warm-started state's :meth:`_keep_nominal`, the pairs scored in one call (a
        state without a warm start pairs its plan with itself, and keeps it)."""
        pairs = torch.stack(
            [
                torch.stack([r.actions, r.actions if w is None else w], dim=1)
                for r, w in zip(results, nominal, strict=True)
            ],
            dim=0,
        )  # (B, H, 2, nu)
        costs = self._evaluate_batch(objective, pairs)
        for r, w, c in zip(results, nominal, costs, strict=True):
            if w is not None:
                _take_nominal(r, w, c)

    # ----------------------------------------------------------------- helpers
    def clip(self, actions: Tensor) -> Tensor:
        """Clamp ``(..., nu)`` actions into the bounds (a new tensor)."""
        if self._scalar_bounds is not None:
            return torch.clamp(actions, *self._scalar_bounds)
        return torch.clamp(actions, self.low, self.high)

    def sample_gaussian_(self, noise: Tensor, mean: Tensor, std: Tensor) -> Tensor:
        """Turn standard noise ``(H, N, nu)`` into ``clip(mean + std * noise)`` in place; or a
        batch's ``(B, H, N, nu)``, with means ``(B, H, nu)``.

        Args:
            noise: fresh standard-normal (or colored) noise; overwritten.
            mean: ``(H, nu)`` (or ``(B, H, nu)``).
            std: ``(H, nu)``.

        Returns:
            ``noise``, now the clipped samples.
        """
        noise.mul_(std.unsqueeze(-2)).add_(mean.unsqueeze(-2))
        if self._scalar_bounds is not None:
            return noise.clamp_(*self._scalar_bounds)
        return torch.clamp(noise, self.low, self.high, out=noise)

    def randn(
        self, *shape: int, generator: torch.Generator | None = None, slot: Slot | None = None
    ) -> Tensor:
        """Standard normal samples ``shape = (H, N, nu)`` from ``generator`` (the planner's
        by default), drawn into ``slot(N)`` when given (the same numbers)."""
        g = self.generator if generator is None else generator
        if slot is not None:
            return slot(shape[1]).normal_(generator=g)
        return torch.randn(*shape, generator=g, device=self.device, dtype=self.dtype)

    def rand(self, *shape: int, generator: torch.Generator | None = None, slot: Slot | None = None) -> Tensor:
        """Uniform ``[0, 1)`` samples ``shape = (H, N, nu)`` from ``generator`` (the
        planner's by default), drawn into ``slot(N)`` when given (the same numbers)."""
        g = self.generator if generator is None else generator
        if slot is not None:
            return slot(shape[1]).uniform_(generator=g)
        return torch.rand(*shape, generator=g, device=self.device, dtype=self.dtype)

    def _as_costs(self, costs: Tensor) -> Tensor:
        """The objective's costs in the planner's dtype with NaN and inf as ``+inf`` (so a
        state has a valid candidate exactly where its least cost is below ``inf``)."""
        return torch.nan_to_num(costs.to(self.dtype), nan=math.inf, posinf=math.inf, neginf=math.inf)

    def evaluate(self, objective: Objective, samples_tm: Tensor, rec: _Recorder) -> Tensor:
        """Score time-major samples ``(H, N, nu)``; NaN and inf costs become ``+inf``.

        Returns:
            ``(N,)`` costs.

        Raises:
            PlanningError: if the objective returns the wrong shape or only invalid costs.
        """
        batch = samples_tm.transpose(0, 1)
        n = batch.shape[0]
        costs = objective(batch)
        if not isinstance(costs, Tensor):
            raise PlanningError(f"objective must return a torch.Tensor, got {type(costs).__name__}")
        if costs.shape != (n,):
            raise PlanningError(
                f"objective returned costs of shape {tuple(costs.shape)}, expected ({n},) "
                "for actions of shape (N, H, nu)"
            )
        costs = self._as_costs(costs)
        if not float(costs.min()) < math.inf:
            raise PlanningError(
                f"all {n} candidate costs are NaN or inf: the model or cost produced no "
                "valid rollout (look for NaN states or an unbounded cost)"
            )
        rec.add(batch, costs)
        return costs

    @staticmethod
    def stats(
        costs: Tensor, elite_cost: Tensor | float, std: Tensor, ess: float | None = None
    ) -> IterationStats:
        """Summarise one iteration's costs (``inf`` marks invalid ones, as :meth:`evaluate` leaves them)."""
        n = costs.numel()
        mean_cost = float(costs.mean())
        if mean_cost < math.inf:  # the usual case: an inf (an invalid cost) would make it inf
            num_valid = n
        else:  # count them (or the finite sum overflowed); NaN compares False
            valid = costs < math.inf
            num_valid = int(valid.sum())
            if num_valid < n:
                mean_cost = float(costs[valid].mean()) if num_valid else math.inf
        return IterationStats(
            best_cost=float(costs.min()),
            mean_cost=mean_cost,
            elite_cost=float(elite_cost),
            std=float(std.mean()),
            num_samples=n,
            num_invalid=n - num_valid,
            ess=ess,
        )

    @staticmethod
    def batch_stats(
        costs: Tensor, elite_cost: Tensor, std: Tensor, ess: Tensor | None = None
    ) -> list[IterationStats]:
        """:meth:`stats` of each state's row of ``costs (B, N)`` (``elite_cost``, ``ess``:
        ``(B,)``; ``std`` shared), reduced row by row as :meth:`stats` reduces one state."""
        n = costs.shape[1]
        means = costs.mean(dim=1).tolist()
        num_valid = [n] * len(means)
        if not all(m < math.inf for m in means):  # some row has an invalid cost (or overflowed)
            valid = costs < math.inf
            num_valid = valid.sum(dim=1).tolist()
            means = [
                m if v == n else float(costs[i][valid[i]].mean()) if v else math.inf
                for i, (m, v) in enumerate(zip(means, num_valid, strict=True))
            ]
        best, elite, spread = costs.min(dim=1).values.tolist(), elite_cost.tolist(), float(std.mean())
        esses = ess.tolist() if ess is not None else [None] * len(best)
        return [
            IterationStats(
                best_cost=best[i],
                mean_cost=means[i],
                elite_cost=elite[i],
                std=spread,
                num_samples=n,
                num_invalid=n - num_valid[i],
                ess=esses[i],
            )  # fmt: skip
            for i in range(len(best))
        ]

    def initial_mean(self, warm_start: Tensor | None, horizon: int) -> Tensor:
        """``(H, nu)``: the warm start, or the middle of the bounds at every step."""
        if warm_start is not None:
            return warm_start.clone()
        return self.center.expand(horizon, self.nu).clone()

    def std_tensor(self, std: Any, default_fraction: float, horizon: int) -> Tensor:
        """``(H, nu)`` std from a scalar, a ``(nu,)`` value or None (fraction of the range)."""
        if std is None:
            s = self._span * default_fraction
        else:
            s = torch.as_tensor(std, device=self.device, dtype=self.dtype)
            if s.ndim > 1 or (s.ndim == 1 and s.numel() not in (1, self.nu)):
                raise ValueError(f"std must be a scalar or have shape ({self.nu},), got {tuple(s.shape)}")
            # the least above 0 and the largest below inf (a NaN fails both): two reads of
            # a (nu,) value, or one of a scalar, on every plan
            low, high = (float(s), float(s)) if s.ndim == 0 else (float(s.min()), float(s.max()))
            if not (low > 0 and high < math.inf):
                raise ValueError(f"std must be positive and finite, got {s.tolist()}")
        return s.expand(horizon, self.nu).clone()


def _outside_inference(result: PlanResult) -> PlanResult:
    """``result`` with its plan copied out of inference mode, so that a caller may modify
    it in place or use it with autograd (the copies are ``(H, nu)``; the recorded samples
    are made ordinary tensors by :class:`_Recorder` already)."""
    result.actions, result.mean, result.std = (t.clone() for t in (result.actions, result.mean, result.std))
    return result


def _take_nominal(result: PlanResult, nominal: Tensor, costs: Tensor) -> None:
    """``result``'s plan replaced by ``nominal`` where it costs less (``costs (2,)``: the
    plan's and the nominal's, as just evaluated)."""
    result.nominal_cost = float(costs[1])
    if bool(costs[1] < costs[0]):
        result.actions = nominal.clone()
        result.kept_nominal = True
    result.cost = float(costs.min())


def _pad(samples: Tensor, n: int) -> Tensor:
    """Time-major ``samples (H, m, nu)`` grown to ``n`` sequences with copies of the last."""
    return torch.cat([samples, samples[:, -1:].expand(-1, n - samples.shape[1], -1)], dim=1)


class _BatchBuffer:
    """A batch's samples ``(B, H, N, nu)``, each state drawing into its own ``[b]``.

    Each search draws its next samples only after it is done with its last (it has been
    sent their costs), and only into its own place, so one buffer serves every
    iteration of every state; samples a search made elsewhere are copied in.
    """

    def __init__(self, batch: int, horizon: int, nu: int, device: torch.device, dtype: torch.dtype) -> None:
        self.shape = (batch, horizon, nu)
        self.device, self.dtype = device, dtype
        self.memory: Tensor | None = None

    def memory_of(self, n: int) -> Tensor:
        """The ``(B, H, n, nu)`` buffer itself (made anew when ``n`` changes)."""
        b, h, nu = self.shape
        if self.memory is None or self.memory.shape[2] != n:
            self.memory = torch.empty(b, h, n, nu, device=self.device, dtype=self.dtype)
        return self.memory

    def slot(self, b: int) -> Slot:
        """State ``b``'s ``slot(n) -> (H, n, nu)``."""
        return lambda n: self.memory_of(n)[b]

    def gather(self, samples: list[Tensor]) -> Tensor:
        """The states' samples as one ``(B, H, N, nu)`` tensor: the buffer itself when each
        was drawn into its place, else a stack of them. A state with fewer samples than
        the most (iCEM's first plan after a reset keeps no elites yet) is padded with
        copies of its last sample, whose costs its search is never sent."""
        m = self.memory
        if m is not None and all(
            s.shape == m.shape[1:] and s.data_ptr() == m[i].data_ptr() for i, s in enumerate(samples)
        ):
            return m
        most = max(s.shape[1] for s in samples)
        return torch.stack([s if s.shape[1] == most else _pad(s, most) for s in samples], dim=0)


class _Recorder:
    """Keeps every sampled batch and its costs when asked (the demos draw them)."""

    def __init__(self, enabled: bool) -> None:
        self.samples: list[Tensor] | None = [] if enabled else None
        self.costs: list[Tensor] | None = [] if enabled else None

    def add(self, batch: Tensor, costs: Tensor) -> None:
        if self.samples is not None and self.costs is not None:
            with torch.inference_mode(False):  # the one copy, an ordinary tensor for the caller
                self.samples.append(batch.detach().clone())
                self.costs.append(costs.detach().clone())
