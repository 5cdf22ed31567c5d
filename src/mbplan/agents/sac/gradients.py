"""SAC's gradients written out by the chain rule: autograd's numbers, without its graph.

At SAC's sizes autograd's graph and bookkeeping cost about as much as the products, and
MBPO runs twenty updates per env step, so :class:`~mbplan.agents.sac.learners.SACLearner`
takes these instead; ``tests/agents/test_sac.py`` checks every parameter's gradient
against :class:`~mbplan.agents.sac.learners.AutogradSACLearner`, the supported slow path
(``SACConfig.gradients = "autograd"``) for a change to a loss.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mbplan.agents.sac.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Squashed,
    SquashedGaussianActor,
    TwinQ,
    low_product,
)

# aten's ReLU backward, one kernel over the gradient in place; a public-API fallback
# (torch.where) where this build has no such operator
_threshold_backward = getattr(getattr(torch.ops.aten, "threshold_backward", None), "grad_input", None)


def relu_grad(grad: Tensor, out: Tensor) -> Tensor:
    """``grad * (out > 0)``, a ReLU's backward from its output: eagerly one kernel
    written over ``grad`` (a fresh product here; no second activation-sized buffer);
    under ``torch.compile`` a ``where`` that its fusion folds into what follows."""
    if torch.compiler.is_compiling() or _threshold_backward is None:
        return torch.where(out > 0, grad, 0.0)
    return _threshold_backward(grad, out, 0, grad_input=grad)


def actor_grads(
    actor: SquashedGaussianActor,
    hs: list[Tensor],
    sq: Squashed,
    n: int,
    d_action: Tensor,
    d_logp: Tensor,
    low: bool = False,
) -> list[Tensor]:
    """Each parameter's gradient, in ``parameters()`` order, for a loss with ``dL/da``
    ``(n, nu)`` and ``dL/dlog pi`` (the same for every row), over the first ``n`` rows
    of an ``actor.forward_layers`` pass; the same numbers autograd gives (``low``: the
    hidden-to-hidden products in bfloat16, as in the pass).

    With ``pre = mu + sigma eps`` and ``a = tanh(pre)``: ``da/dpre = 1 - a^2``;
    ``dlog pi/dpre = 2a (1 - a^2) / (1 - a^2 + 1e-6)`` (the tanh term; the Gaussian
    term's dependence on ``mu`` and ``sigma`` through ``pre`` cancels); ``dlog pi/dlog
    sigma = -1`` directly, ``dpre/dlog sigma = sigma eps``, and nothing where the
    clamp is active.
    """
    a = sq.action[:n]
    one_m = 1 - a * a
    d_pre = d_action * one_m + d_logp * 2 * a * one_m / (one_m + 1e-6)
    raw = sq.raw_log_std[:n]
    inside = (raw >= LOG_STD_MIN) & (raw <= LOG_STD_MAX)
    d_ls = (d_pre * sq.std[:n] * sq.eps[:n] - d_logp) * inside
    d = torch.cat([d_pre, d_ls], dim=-1)  # (n, 2 nu): d out
    w_head, _ = actor.head()
    nu = a.shape[1]
    h = hs[-1][:n]
    g_head = d.t() @ h
    b_head = d.sum(0)
    head = [g_head[:nu], b_head[:nu], g_head[nu:], b_head[nu:]]  # mu, then log_std
    d = relu_grad(d @ w_head, h)
    layers = actor.body_layers()
    body: list[Tensor] = []
    for i in range(len(layers) - 1, -1, -1):
        x = hs[i][:n]
        hidden = low and i > 0
        body = [low_product(d.t(), x) if hidden else d.t() @ x, d.sum(0), *body]
        if i > 0:
            d = relu_grad(low_product(d, layers[i].weight) if hidden else d @ layers[i].weight, x)
    return body + head


def _q_backward(
    q: TwinQ, inputs: list[Tensor], dq: Tensor, weights: bool, low: bool = False
) -> tuple[list[Tensor], Tensor]:
    """Back through the layers from ``dL/dQ`` ``(2, B)``: the weights' and biases'
    gradients (when ``weights``) and the gradient at the first layer's output."""
    d = dq.unsqueeze(-1)
    grads: list[Tensor] = []
    layers = q.layers()
    last = len(layers) - 1
    for i in range(last, -1, -1):
        mm = low_product if low and 0 < i < last else torch.bmm
        if weights:
            grads.append(d.sum(1, keepdim=True))
            grads.append(mm(inputs[i].transpose(1, 2), d))
        if i > 0:
            w_t = layers[i][0].transpose(1, 2)
            if w_t.shape[1] == 1 and not torch.compiler.is_compiling():
                # from the one-output layer the product is an outer one (K = 1): each entry is
                # one multiplication, as the gemm makes it, at a sixth of its call's cost
                back = d * w_t
            else:
                back = mm(d, w_t)
            d = relu_grad(back, inputs[i])
    return grads[::-1], d


def twin_q_grads(q: TwinQ, inputs: list[Tensor], dq: Tensor, low: bool = False) -> list[Tensor]:
    """Each parameter's gradient, in ``parameters()`` order (the weights, then the
    biases), from ``dL/dQ`` ``(2, B)`` (``inputs`` from ``q.forward_layers`` with
    the same ``low``); the same numbers autograd gives."""
    grads, _ = _q_backward(q, inputs, dq, weights=True, low=low)
    return grads[0::2] + grads[1::2]


def twin_q_input_grad(q: TwinQ, inputs: list[Tensor], dq: Tensor, start: int, low: bool = False) -> Tensor:
    """``dL/dx[:, start:]`` ``(B, d - start)`` summed over both networks, from
    ``dL/dQ`` ``(2, B)``; the weights' gradients are not formed."""
    _, d = _q_backward(q, inputs, dq, weights=False, low=low)
    return torch.bmm(d, q.layers()[0][0][:, start:, :].transpose(1, 2)).sum(0)
