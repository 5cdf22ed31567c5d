"""Adam steps on gradients handed in, through torch's fused kernel.

``torch.optim.Adam.step`` spends more time in Python bookkeeping than its kernel takes on
a SAC-sized network; :class:`FusedAdamStep` runs the same step on the optimisers' own
state, eagerly in one kernel call, or as plain tensor operations that ``torch.compile``
fuses with the work that made the gradients.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

#: torch's fused Adam kernel (a private call); None where this torch build has none.
_FUSED_ADAM = getattr(torch, "_fused_adam_", None)


class FusedAdamStep:
    """Adam steps for one or more ``Adam(fused=True)`` optimisers, on gradients handed in.

    ``torch.optim.Adam.step`` spends more time in Python bookkeeping (hooks, grouping,
    argument checks) than its kernel takes on a SAC network, twenty times per env step.
    :meth:`apply` runs the same step on the optimisers' own state tensors: eagerly, one
    call of torch's fused Adam kernel; under ``torch.compile``, the same arithmetic as
    tensor operations, which the compiler fuses with the work that made the gradients
    (one pass over each parameter instead of a kernel of its own). The state is
    created as ``Adam.step`` creates it (zero moments, a float32 step counter on the
    parameter's device) if it does not exist yet. Step the optimisers only through this
    object (see :meth:`lists`), save them with :meth:`state_dict`, and call
    :meth:`reset` after their ``load_state_dict``.

    Nothing here is SAC's: any set of ``Adam(fused=True)`` optimisers whose gradients
    are computed by hand can be stepped this way. The eager kernel is a private torch
    call (``torch._fused_adam_``); where a torch build lacks it, :meth:`apply` takes
    the public tensor-operation path it uses under compile, with the same arithmetic.

    Args:
        optimisers: ``torch.optim.Adam`` objects built with ``fused=True``, one
            parameter group each, with the same hyperparameters.
        flush_every: eager steps between flushes of subnormal moments (see
            :meth:`apply`); None: never, so every step is ``Adam.step``'s to the bit
            (the ensembles' fits, whose SiLU gradients are never held at zero).
        params: the parameters stepped, in the optimisers' order (None: all of them);
            the others are left as ``Adam.step`` leaves a parameter without a gradient
            (no state, no step): a deterministic ensemble's unused variance bounds.

    Raises:
        ValueError: for another optimiser, several groups or differing settings.
    """

    KEYS = ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize")
    #: Eager steps between flushes of subnormal moments (see :meth:`apply`).
    FLUSH_EVERY = 64

    def __init__(
        self,
        *optimisers: torch.optim.Optimizer,
        flush_every: int | None = FLUSH_EVERY,
        params: list[Tensor] | None = None,
    ) -> None:
        groups = [o.param_groups for o in optimisers]
        if any(
            not isinstance(o, torch.optim.Adam) or len(g) != 1 or not g[0]["fused"]
            for o, g in zip(optimisers, groups, strict=True)
        ):
            raise ValueError("FusedAdamStep takes Adam(fused=True) optimisers with one parameter group")
        settings = {tuple(g[0][k] for k in self.KEYS) for g in groups}
        if len(settings) != 1 or groups[0][0]["amsgrad"] or groups[0][0]["maximize"]:
            raise ValueError(f"FusedAdamStep needs one set of plain Adam settings, got {settings}")
        self.optimisers = optimisers
        self.flush_every = flush_every
        self._only = None if params is None else {id(p) for p in params}
        self.group = groups[0][0]
        self._lists: tuple[list[Tensor], ...] | None = None
        self._taken = 0  # steps so far, read from the counters by lists()

    def reset(self) -> None:
        """Forget the cached state tensors (after the optimisers' ``load_state_dict``)."""
        self._lists = None

    def apply(self, grads: list[Tensor]) -> None:
        """One Adam step with ``grads``, in the optimisers' parameter order.

        Moments that fall below the dtype's normal range are set to zero (every step
        under compile, where it is one more operation in the fused kernel; every
        ``flush_every`` steps eagerly; never if ``flush_every`` is None). A gradient
        that stays zero (a dead ReLU's weights) decays its moments through the
        subnormal range, where x86 arithmetic is ~100x slower: a tenth of SAC's moments
        were there after 6 000 MBPO updates, making its update ~1.3x slower. At that
        size they change no step.
        """
        params, exp_avgs, exp_avg_sqs, steps = self.lists()
        g = self.group
        if steps[0] is steps[-1]:
            steps[0].add_(1)
        else:
            for t in steps:
                t.add_(1)
        lr, (beta1, beta2), eps, decay = g["lr"], g["betas"], g["eps"], g["weight_decay"]
        if not torch.compiler.is_compiling() and _FUSED_ADAM is not None:
            _FUSED_ADAM(
                params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=lr,
                beta1=beta1, beta2=beta2, weight_decay=decay, eps=eps, maximize=False,
            )  # fmt: skip
            self._taken += 1
            if self.flush_every is not None and self._taken % self.flush_every == 0:
                for t in (*exp_avgs, *exp_avg_sqs):
                    t.masked_fill_(t.abs() < torch.finfo(t.dtype).tiny, 0.0)
            return
        # the bias corrections 1 - beta^t as -expm1(t log beta): float32 to a few units in
        # the last place (1 - beta^t itself loses ~1e-4 near beta = 0.999); once for a
        # shared counter
        counters = steps[:1] if steps[0] is steps[-1] else steps
        log1, log2 = (math.log(b) if b > 0 else -math.inf for b in (beta1, beta2))
        sizes = [lr / -torch.expm1(t * log1) for t in counters]
        roots = [(-torch.expm1(t * log2)).sqrt() for t in counters]
        for i, (p, grad, m, v) in enumerate(zip(params, grads, exp_avgs, exp_avg_sqs, strict=True)):
            if decay:
                grad = grad + decay * p
            m.lerp_(grad, 1 - beta1)
            v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            if self.flush_every is not None:
                tiny = torch.finfo(m.dtype).tiny
                m.masked_fill_(m.abs() < tiny, 0.0)
                v.masked_fill_(v < tiny, 0.0)
            j = i if len(counters) > 1 else 0
            p.sub_(sizes[j] * m / (v.sqrt() / roots[j] + eps))

    def lists(self) -> tuple[list[Tensor], ...]:
        """Parameters, first and second moments and step counters, in kernel order.

        Equal step counters become one tensor, so a step adds once, not once per
        parameter (``torch._foreach_add_`` on CPU scalars is a loop of small ops).
        ``Adam.step`` must then not run on these optimisers, as it would add once per
        parameter to the shared counter; :meth:`state_dict` hands out unshared copies.
        """
        if self._lists is not None:
            return self._lists
        stepped = [
            (o, p)
            for o in self.optimisers
            for p in o.param_groups[0]["params"]
            if self._only is None or id(p) in self._only
        ]
        for o, p in stepped:
            if p not in o.state:  # as Adam.step would create it on its first call
                o.state[p] = dict(
                    step=torch.zeros((), dtype=torch.float32, device=p.device),
                    exp_avg=torch.zeros_like(p, memory_format=torch.preserve_format),
                    exp_avg_sq=torch.zeros_like(p, memory_format=torch.preserve_format),
                )
        params = [p for _, p in stepped]
        states = [o.state[p] for o, p in stepped]
        steps = [s["step"] for s in states]
        if len({float(t) for t in steps}) == 1:
            for s in states:
                s["step"] = steps[0]
            steps = [steps[0]] * len(states)
        self._lists = params, [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states], steps
        self._taken = int(steps[0])  # so a resumed run flushes at the same steps
        return self._lists

    @staticmethod
    def state_dict(optimiser: torch.optim.Optimizer) -> dict[str, Any]:
        """``optimiser.state_dict()`` with a step counter of its own per parameter."""
        sd = optimiser.state_dict()
        sd["state"] = {k: {**v, "step": v["step"].clone()} for k, v in sd["state"].items()}
        return sd
