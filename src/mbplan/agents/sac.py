"""Soft actor-critic (Haarnoja et al. 2018), with Stable-Baselines3's defaults.

:class:`SACLearner` is the update rule alone (it is reused by MBPO): twin Q networks
and their Polyak-averaged targets, a tanh-squashed Gaussian policy, and the entropy
temperature tuned towards ``-dim(A)``. Per gradient step, in this order: the
temperature loss ``-log(alpha) (log pi + H_target)``, the critics' loss
``1/2 sum_i (Q_i(s, a) - y)^2`` with ``y = r + gamma (1 - done) (min_i Q'_i(s', a') -
alpha log pi(a'|s'))``, the actor's loss ``alpha log pi(a|s) - min_i Q_i(s, a)``, then
``Q' <- tau Q + (1 - tau) Q'``. Actions live in ``[-1, 1]`` and are scaled to the
env's bounds only when they reach it. The gradients are written out by the chain rule
(autograd's numbers, checked against :class:`AutogradSACLearner` in the tests) and the
Adam steps call torch's fused kernel directly (:class:`FusedAdamStep`): at SAC's sizes
autograd's and ``torch.optim``'s bookkeeping cost about as much as the arithmetic, and
MBPO runs twenty updates per env step. The temperature's Adam step is taken with the
actor's; its new value is first used by the next update either way. The whole update
is one function of tensors (two passes, critics then actor, each followed by its Adam
step, then the Polyak average), so ``compile`` hands it to ``torch.compile`` as one
graph (Adam's arithmetic fused into the kernels that make the gradients), and
``bfloat16`` runs its hidden-to-hidden products in bfloat16 (float32 accumulation,
weights and Adam).

:class:`SAC` is the agent: uniform random actions for ``learning_starts`` steps, then
one update per env step; a deterministic evaluation every ``eval_every`` steps; a
checkpoint (networks, optimisers, temperature, replay buffer, generators, counters)
at each evaluation and on SIGINT/SIGTERM; ``resume`` continues from it.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import FrameType
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from mbplan.agents.evaluation import episode_returns
from mbplan.buffer import ReplayBuffer, TransitionBatch
from mbplan.runs import (
    RunDir,
    RunError,
    changed_settings,
    check_command,
    load_state,
    mbplan_version,
    read_file,
    save_state,
)
from mbplan.tasks import Task, find_task

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

_threshold_backward = torch.ops.aten.threshold_backward.grad_input


def _relu_grad(grad: Tensor, out: Tensor) -> Tensor:
    """``grad * (out > 0)``, a ReLU's backward from its output: eagerly one kernel
    written over ``grad`` (a fresh product here; no second activation-sized buffer);
    under ``torch.compile`` a ``where`` that its fusion folds into what follows."""
    if torch.compiler.is_compiling():
        return torch.where(out > 0, grad, 0.0)
    return _threshold_backward(grad, out, 0, grad_input=grad)


#: The precision of the update's hidden-to-hidden products under ``SACConfig.bfloat16``.
LOW = torch.bfloat16


def _low_product(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` (2-D or batched) from bfloat16 copies, accumulated in float32 by the
    kernel and returned as float32 (rounded to bfloat16's 8 bits on the way)."""
    product = torch.bmm if a.ndim == 3 else torch.mm
    return product(a.to(LOW), b.to(LOW)).float()


def mlp(sizes: list[int]) -> nn.Sequential:
    """ReLU MLP with the given layer sizes (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SquashedGaussianActor(nn.Module):
    """``a = tanh(mu(s) + sigma(s) eps)``, with its log-density.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        hidden: hidden layer sizes (at least one).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("the actor needs at least one hidden layer")
        self.body = mlp([obs_dim, *hidden])
        self.body.append(nn.ReLU())
        self.mu = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def body_layers(self) -> list[nn.Linear]:
        """The body's linear layers, input first (each is followed by a ReLU)."""
        return [m for m in self.body if isinstance(m, nn.Linear)]

    def forward(
        self, obs: Tensor, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Actions ``(B, nu)`` in ``[-1, 1]`` and their log-probabilities ``(B,)``."""
        shape = (obs.shape[0], self.mu.out_features)
        if deterministic:
            eps = obs.new_zeros(shape)
        else:
            eps = torch.randn(shape, generator=generator, device=obs.device, dtype=obs.dtype)
        _, sq = self.forward_layers(obs, eps)
        return sq.action, sq.log_prob

    def head(self) -> tuple[Tensor, Tensor]:
        """The mean and log-std heads as one ``(2 nu, h)`` layer and its bias."""
        return torch.cat([self.mu.weight, self.log_std.weight]), torch.cat([self.mu.bias, self.log_std.bias])

    def forward_layers(self, x: Tensor, eps: Tensor, low: bool = False) -> tuple[list[Tensor], Squashed]:
        """The squashed sample for inputs ``x`` ``(R, nx)`` and noise ``eps`` ``(R, nu)``,
        and each layer's input (``x``, then the ReLU outputs), which :meth:`grads`
        takes; ``low``: the hidden-to-hidden products in bfloat16."""
        hs = [x]
        h = x
        for i, lin in enumerate(self.body_layers()):
            if low and i > 0:
                h = _low_product(h, lin.weight.t()).add_(lin.bias).relu_()
            else:
                h = torch.addmm(lin.bias, h, lin.weight.t()).relu_()
            hs.append(h)
        w, b = self.head()
        out = torch.addmm(b, h, w.t())
        nu = eps.shape[1]
        return hs, squash(out[:, :nu], out[:, nu:], eps)

    def grads(
        self, hs: list[Tensor], sq: Squashed, n: int, d_action: Tensor, d_logp: Tensor, low: bool = False
    ) -> list[Tensor]:
        """Each parameter's gradient, in ``parameters()`` order, for a loss with ``dL/da``
        ``(n, nu)`` and ``dL/dlog pi`` (the same for every row), over the first ``n`` rows
        of a :meth:`forward_layers` pass; the same numbers autograd gives (``low``: the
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
        w_head, _ = self.head()
        nu = a.shape[1]
        h = hs[-1][:n]
        g_head = d.t() @ h
        b_head = d.sum(0)
        head = [g_head[:nu], b_head[:nu], g_head[nu:], b_head[nu:]]  # mu, then log_std
        d = _relu_grad(d @ w_head, h)
        layers = self.body_layers()
        body: list[Tensor] = []
        for i in range(len(layers) - 1, -1, -1):
            x = hs[i][:n]
            hidden = low and i > 0
            body = [_low_product(d.t(), x) if hidden else d.t() @ x, d.sum(0), *body]
            if i > 0:
                d = _relu_grad(_low_product(d, layers[i].weight) if hidden else d @ layers[i].weight, x)
        return body + head


class Squashed(NamedTuple):
    """One pass of the squashed Gaussian, with what its gradient needs (rows ``B``, ``nu``).

    Attributes:
        raw_log_std: the log-std head's output before clamping ``(B, nu)``.
        std: ``exp(clamp(raw_log_std))`` ``(B, nu)``.
        eps: the standard-normal noise ``(B, nu)``.
        action: ``tanh(mu + std eps)`` ``(B, nu)``.
        log_prob: ``(B,)``.
    """

    raw_log_std: Tensor
    std: Tensor
    eps: Tensor
    action: Tensor
    log_prob: Tensor


def squash(mu: Tensor, raw_log_std: Tensor, eps: Tensor) -> Squashed:
    """``a = tanh(mu + sigma eps)`` and ``log pi(a)`` by the change of variables.

    ``log pi(a) = sum_j [log N(eps_j) - log sigma_j - log(1 - a_j^2 + 1e-6)]``; the
    1e-6 keeps the log finite as ``|a| -> 1``.
    """
    log_std = raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    std = log_std.exp()
    action = torch.tanh(torch.addcmul(mu, std, eps))
    gauss = -0.5 * eps * eps - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = (gauss - torch.log(1 - action * action + 1e-6)).sum(-1)
    return Squashed(raw_log_std, std, eps, action, log_prob)


class TwinQ(nn.Module):
    """Two independent Q networks ``Q_i(s, a)``, evaluated together.

    Layer ``l`` of both networks is one ``(2, d_in, d_out)`` weight and ``(2, 1, d_out)``
    bias applied with one ``bmm`` and an in-place add, so the twins cost one product per
    layer, not two. Each network's layers start as ``nn.Linear``'s do (weights and
    biases uniform in ``+-1 / sqrt(d_in)``), so the pair is the same as two separate MLPs.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        hidden: hidden layer sizes.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(d_in)
            self.weights.append(nn.Parameter(torch.empty(2, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(2, 1, d_out).uniform_(-bound, bound)))

    def forward(self, obs: Tensor, act: Tensor) -> tuple[Tensor, Tensor]:
        """``(B,)`` and ``(B,)``."""
        q, _ = self.forward_layers(torch.cat([obs, act], dim=-1))
        return q[0], q[1]

    def forward_layers(self, x: Tensor, low: bool = False) -> tuple[Tensor, list[Tensor]]:
        """``Q`` of both networks ``(2, B)`` for inputs ``x`` ``(B, d)``, and each layer's
        input (``(2, B, d)``, then the ReLU outputs ``(2, B, h)``), which :meth:`grads`
        and :meth:`input_grad` take; ``low``: the hidden-to-hidden products in bfloat16
        (the first layer and the one that makes ``Q`` stay float32)."""
        h = x.expand(2, *x.shape)
        inputs = [h]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            product = _low_product(h, w) if low and 0 < i < last else torch.bmm(h, w)
            h = product.add_(b)  # cheaper than baddbmm's broadcast copy of b
            if i < last:
                h = h.relu_()
                inputs.append(h)
        return h.squeeze(-1), inputs

    def _backward(
        self, inputs: list[Tensor], dq: Tensor, weights: bool, low: bool = False
    ) -> tuple[list[Tensor], Tensor]:
        """Back through the layers from ``dL/dQ`` ``(2, B)``: the weights' and biases'
        gradients (when ``weights``) and the gradient at the first layer's output."""
        d = dq.unsqueeze(-1)
        grads: list[Tensor] = []
        last = len(self.weights) - 1
        for i in range(last, -1, -1):
            mm = _low_product if low and 0 < i < last else torch.bmm
            if weights:
                grads.append(d.sum(1, keepdim=True))
                grads.append(mm(inputs[i].transpose(1, 2), d))
            if i > 0:
                d = _relu_grad(mm(d, self.weights[i].transpose(1, 2)), inputs[i])
        return grads[::-1], d

    def grads(self, inputs: list[Tensor], dq: Tensor, low: bool = False) -> list[Tensor]:
        """Each parameter's gradient, in ``parameters()`` order (the weights, then the
        biases), from ``dL/dQ`` ``(2, B)`` (``inputs`` from :meth:`forward_layers` with
        the same ``low``); the same numbers autograd gives."""
        grads, _ = self._backward(inputs, dq, weights=True, low=low)
        return grads[0::2] + grads[1::2]

    def input_grad(self, inputs: list[Tensor], dq: Tensor, start: int, low: bool = False) -> Tensor:
        """``dL/dx[:, start:]`` ``(B, d - start)`` summed over both networks, from
        ``dL/dQ`` ``(2, B)``; the weights' gradients are not formed."""
        _, d = self._backward(inputs, dq, weights=False, low=low)
        return torch.bmm(d, self.weights[0][:, start:, :].transpose(1, 2)).sum(0)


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

    Args:
        optimisers: ``torch.optim.Adam`` objects built with ``fused=True``, one
            parameter group each, with the same hyperparameters.

    Raises:
        ValueError: for another optimiser, several groups or differing settings.
    """

    KEYS = ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize")
    #: Eager steps between flushes of subnormal moments (see :meth:`apply`).
    FLUSH_EVERY = 64

    def __init__(self, *optimisers: torch.optim.Optimizer) -> None:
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
        :attr:`FLUSH_EVERY` steps eagerly). A gradient that stays zero (a dead ReLU's
        weights) decays its moments through the subnormal range, where x86 arithmetic
        is ~100x slower: a tenth of SAC's moments were there after 6 000 MBPO updates,
        making its update ~1.3x slower. At that size they change no step.
        """
        params, exp_avgs, exp_avg_sqs, steps = self.lists()
        g = self.group
        if steps[0] is steps[-1]:
            steps[0].add_(1)
        else:
            torch._foreach_add_(steps, 1)
        lr, (beta1, beta2), eps, decay = g["lr"], g["betas"], g["eps"], g["weight_decay"]
        if not torch.compiler.is_compiling():
            torch._fused_adam_(
                params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=lr,
                beta1=beta1, beta2=beta2, weight_decay=decay, eps=eps, maximize=False,
            )  # fmt: skip
            self._taken += 1
            if self._taken % self.FLUSH_EVERY == 0:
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
            tiny = torch.finfo(m.dtype).tiny
            m.lerp_(grad, 1 - beta1).masked_fill_(m.abs() < tiny, 0.0)
            v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2).masked_fill_(v < tiny, 0.0)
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
        params = [p for o in self.optimisers for p in o.param_groups[0]["params"]]
        for o in self.optimisers:
            for p in o.param_groups[0]["params"]:
                if p not in o.state:  # as Adam.step would create it on its first call
                    o.state[p] = dict(
                        step=torch.zeros((), dtype=torch.float32, device=p.device),
                        exp_avg=torch.zeros_like(p, memory_format=torch.preserve_format),
                        exp_avg_sq=torch.zeros_like(p, memory_format=torch.preserve_format),
                    )
        states = [o.state[p] for o in self.optimisers for p in o.param_groups[0]["params"]]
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


@dataclass
class SACConfig:
    """SAC's settings; the defaults are Stable-Baselines3's.

    Attributes:
        env: Gymnasium id.
        total_steps: env steps in all.
        seed: seeds the networks, the buffer, the action noise and the env resets.
        learning_starts: uniform random actions before the first update.
        batch_size: transitions per update.
        learning_rate: Adam's, for actor, critics and temperature.
        gamma: discount.
        tau: Polyak coefficient of the target critics.
        hidden: hidden layer sizes of actor and critics.
        buffer_size: replay capacity.
        gradient_steps: updates per env step.
        init_alpha: initial entropy temperature.
        target_entropy: the temperature's target; ``-dim(A)`` when None.
        eval_every: env steps between deterministic evaluations.
        eval_episodes: episodes per evaluation.
        max_steps: episode length (the env's limit when None).
        device: ``"cpu"`` or ``"cuda"``.
        compile: ``torch.compile`` the whole update as one graph (the same numbers to
            float rounding; ~15 s of compiling at the first update).
        bfloat16: the update's hidden-to-hidden products in bfloat16 (AMX on recent
            Intel CPUs; float32 accumulation, weights, Adam, sums and the first and last
            layers); with ``compile``, whose fusion absorbs the casts.
    """

    env: str = "Pendulum-v1"
    total_steps: int = 20_000
    seed: int = 0
    learning_starts: int = 100
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    buffer_size: int = 1_000_000
    gradient_steps: int = 1
    init_alpha: float = 1.0
    target_entropy: float | None = None
    eval_every: int = 1000
    eval_episodes: int = 5
    max_steps: int | None = None
    device: str = "cpu"
    compile: bool = False
    bfloat16: bool = False


class SACLearner:
    """The SAC update rule (see the module docstring).

    Args:
        obs_dim: observation size.
        act_dim: action size.
        config: learning rate, discount, Polyak ``tau``, sizes, temperature settings.
        seed: seeds the networks and the policy noise.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, seed: int) -> None:
        torch.manual_seed(seed)  # network initialisation only; sampling has its own generator
        self.device = torch.device(config.device)
        hidden = list(config.hidden)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, hidden).to(self.device)
        self.critic = TwinQ(obs_dim, act_dim, hidden).to(self.device)
        self.critic_target = TwinQ(obs_dim, act_dim, hidden).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(config.init_alpha), device=self.device, requires_grad=True)
        self.target_entropy = float(-act_dim if config.target_entropy is None else config.target_entropy)
        lr = config.learning_rate
        # fused: one kernel per step for all of a network's tensors (CPU and CUDA)
        # instead of a dozen small ops per tensor; the same Adam arithmetic
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=lr, fused=True)
        # the temperature's step can wait for the actor's: its new value is first used next update
        self._critic_step = FusedAdamStep(self.critic_opt)
        self._actor_alpha_step = FusedAdamStep(self.actor_opt, self.alpha_opt)
        self.gamma, self.tau = config.gamma, config.tau
        self.bfloat16 = config.bfloat16
        self._params: list[Tensor] = list(self.critic.parameters())
        # under compile, the whole update below (both passes, both Adam steps and the
        # Polyak average) is one graph, so the compiler fuses each parameter's Adam and
        # Polyak arithmetic with the kernels that made its gradient
        self._update_fn = (
            torch.compile(self._update_pass, dynamic=False) if config.compile else self._update_pass
        )
        self._target_params: list[Tensor] = list(self.critic_target.parameters())
        self.generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.updates = 0

    @property
    def alpha(self) -> float:
        """The current entropy temperature."""
        return float(self.log_alpha.detach().exp())

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """``(nu,)`` action in ``[-1, 1]`` for one observation."""
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
            a, _ = self.actor(o, deterministic=deterministic, generator=self.generator)
        return a[0].cpu().numpy()

    @torch.no_grad()
    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step on each loss; actions in the batch are in ``[-1, 1]``.

        The gradients are written out (chain rule through the layers kept from the
        forward passes) rather than left to autograd: the same numbers without
        autograd's graph and bookkeeping, which at these sizes cost about as much as
        the products (``tests/agents/test_sac.py`` checks every parameter against
        :class:`AutogradSACLearner`). The policy runs once on ``s`` and ``s'`` together.
        """
        dev = self.device
        obs = torch.as_tensor(batch.obs, device=dev)
        act = torch.as_tensor(batch.action, device=dev)
        rew = torch.as_tensor(batch.reward, device=dev)
        nxt = torch.as_tensor(batch.next_obs, device=dev)
        done = torch.as_tensor(batch.terminated, device=dev, dtype=torch.float32)  # timeouts bootstrap
        n, nu = act.shape
        g = self.generator
        eps = torch.cat(
            [torch.randn((n, nu), generator=g, device=dev), torch.randn((n, nu), generator=g, device=dev)]
        )
        for adam in (self._critic_step, self._actor_alpha_step):
            adam.lists()  # the Adam state is made (once) outside the compiled graph
        critic_loss, actor_loss, alpha, entropy = self._update_fn(obs, act, rew, nxt, done, eps).tolist()
        self.updates += 1
        return dict(critic_loss=critic_loss, actor_loss=actor_loss, alpha=alpha, entropy=entropy)

    @torch.no_grad()
    def warm_up(self, batch_size: int) -> None:
        """Run the update once on a zero batch of ``batch_size`` rows and undo it, which
        compiles it under ``compile`` (ahead of the first update, so it is not timed with
        it): every parameter, moment, step counter and the generator are as before."""
        dev, obs_dim, nu = self.device, self.actor.body_layers()[0].in_features, self.actor.mu.out_features
        # distinct tensors: the compiled graph is specialised on which inputs alias
        obs, nxt = (torch.zeros(batch_size, obs_dim, device=dev) for _ in range(2))
        rew, done = (torch.zeros(batch_size, device=dev) for _ in range(2))
        act, eps = torch.zeros(batch_size, nu, device=dev), torch.zeros(2 * batch_size, nu, device=dev)
        adams = (self._critic_step, self._actor_alpha_step)
        lists = [ts for adam in adams for ts in adam.lists()]
        state = {id(t): t for ts in [*lists, self._target_params] for t in ts}  # steps are shared
        saved, taken = {k: t.clone() for k, t in state.items()}, [adam._taken for adam in adams]
        self._update_fn(obs, act, rew, nxt, done, eps)
        for k, t in state.items():
            t.copy_(saved[k])
        for adam, n in zip(adams, taken, strict=True):
            adam._taken = n

    def _update_pass(
        self, obs: Tensor, act: Tensor, rew: Tensor, nxt: Tensor, done: Tensor, eps: Tensor
    ) -> Tensor:
        """One update on tensors (see :meth:`update`; ``eps`` ``(2B, nu)`` the policy's
        noise on ``s`` and ``s'``): critics' pass and Adam step, actor's pass and its and
        the temperature's Adam step, Polyak average. Returns ``(4,)``: the critics' and
        the actor's loss, ``alpha`` (before its step) and the policy's entropy estimate."""
        n = obs.shape[0]
        critic_grads, critic_loss, hs, sq, alpha = self._critic_pass(obs, act, rew, nxt, done, eps)
        log_pi = sq.log_prob[:n]
        self._critic_step.apply(critic_grads)
        actor_grads, actor_loss = self._actor_pass(obs, hs, sq, alpha)
        # temperature: d/dlog(alpha) of -log(alpha) (log pi + H_target), batch mean
        self._actor_alpha_step.apply([*actor_grads, -(log_pi.mean() + self.target_entropy)])
        torch._foreach_lerp_(self._target_params, self._params, self.tau)  # Q' <- Q' + tau (Q - Q')
        return torch.stack([critic_loss, actor_loss, alpha, -log_pi.mean()])

    def _critic_pass(
        self, obs: Tensor, act: Tensor, rew: Tensor, nxt: Tensor, done: Tensor, eps: Tensor
    ) -> tuple[list[Tensor], Tensor, list[Tensor], Squashed, Tensor]:
        """The policy on ``s`` and ``s'`` (rows ``2B``, noise ``eps``), the TD target and
        the critics' gradients (``parameters()`` order) and loss; the policy's layers,
        its squashed sample and ``alpha`` for :meth:`_actor_pass`. No state changes."""
        n = obs.shape[0]
        low = self.bfloat16
        hs, sq = self.actor.forward_layers(torch.cat([obs, nxt]), eps, low)
        alpha = self.log_alpha.exp()
        # critics: dL/dQ_i = (Q_i - y) / B for L = 1/2 sum_i mean (Q_i - y)^2
        q_t, _ = self.critic_target.forward_layers(torch.cat([nxt, sq.action[n:]], dim=-1), low)
        y = rew + self.gamma * (1 - done) * (torch.min(q_t[0], q_t[1]) - alpha * sq.log_prob[n:])
        q, inputs = self.critic.forward_layers(torch.cat([obs, act], dim=-1), low)
        diff = q - y
        critic_loss = 0.5 * (diff * diff).mean(1).sum()
        return self.critic.grads(inputs, diff / n, low), critic_loss, hs, sq, alpha

    def _actor_pass(
        self, obs: Tensor, hs: list[Tensor], sq: Squashed, alpha: Tensor
    ) -> tuple[list[Tensor], Tensor]:
        """The actor's gradients (``parameters()`` order) and loss ``mean(alpha log pi -
        min_i Q_i(s, pi))``, through the critics as they are now (after their step)."""
        n = obs.shape[0]
        low = self.bfloat16
        q_pi, inputs = self.critic.forward_layers(torch.cat([obs, sq.action[:n]], dim=-1), low)
        first = q_pi[0] <= q_pi[1]  # the min's gradient goes to the smaller twin
        actor_loss = (alpha * sq.log_prob[:n] - torch.where(first, q_pi[0], q_pi[1])).mean()
        dq = torch.stack([first, ~first]).to(q_pi.dtype).mul_(-1.0 / n)
        d_action = self.critic.input_grad(inputs, dq, start=obs.shape[1], low=low)
        return self.actor.grads(hs, sq, n, d_action, alpha / n, low), actor_loss

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, temperature, generator, counter."""
        return dict(
            actor=self.actor.state_dict(),
            critic=self.critic.state_dict(),
            critic_target=self.critic_target.state_dict(),
            log_alpha=self.log_alpha.detach().clone(),
            actor_opt=FusedAdamStep.state_dict(self.actor_opt),
            critic_opt=FusedAdamStep.state_dict(self.critic_opt),
            alpha_opt=FusedAdamStep.state_dict(self.alpha_opt),
            generator=self.generator.get_state(),
            updates=self.updates,
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self._critic_step.reset()
        self._actor_alpha_step.reset()
        self.generator.set_state(state["generator"])
        self.updates = int(state["updates"])


class AutogradSACLearner(SACLearner):
    """:class:`SACLearner` with autograd's gradients: the same losses, in the same order.

    The reference the hand-written gradients are tested and timed against
    (``tests/agents/test_sac.py``, ``benchmarks/sac_update.py``); slower, otherwise
    interchangeable (the same parameters, optimisers and checkpoints).
    """

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step on each loss, by autograd."""
        dev = self.device
        obs, act, rew, nxt = (
            torch.as_tensor(x, device=dev) for x in (batch.obs, batch.action, batch.reward, batch.next_obs)
        )
        done = torch.as_tensor(batch.terminated, device=dev, dtype=torch.float32)
        pi, log_pi = self.actor(obs, generator=self.generator)
        alpha = self.log_alpha.detach().exp()
        self.alpha_opt.zero_grad()
        (-(self.log_alpha * (log_pi.detach() + self.target_entropy)).mean()).backward()
        self.alpha_opt.step()
        with torch.no_grad():
            a2, log_p2 = self.actor(nxt, generator=self.generator)
            y = rew + self.gamma * (1 - done) * (torch.min(*self.critic_target(nxt, a2)) - alpha * log_p2)
        q1, q2 = self.critic(obs, act)
        critic_loss = 0.5 * (F.mse_loss(q1, y) + F.mse_loss(q2, y))
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.critic.requires_grad_(False)  # only dQ/da is needed here
        actor_loss = (alpha * log_pi - torch.min(*self.critic(obs, pi))).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._params, self.tau)
        self.updates += 1
        return dict(
            critic_loss=critic_loss.item(),
            actor_loss=actor_loss.item(),
            alpha=alpha.item(),
            entropy=-log_pi.detach().mean().item(),
        )


def evaluate(env: gym.Env, act: Any, episodes: int, seed: int, scale: Any) -> float:
    """Mean return of ``episodes`` deterministic episodes (seeds ``seed, seed + 1, ...``)."""
    return sum(episode_returns(env, lambda obs: scale(act(obs)), episodes, seed)) / episodes


class SAC:
    """The SAC agent writing to a run directory (see the module docstring).

    Args:
        config: the run's settings.
        out: run directory.
        quiet: no per-evaluation lines.
    """

    name = "SAC"
    #: Settings added after checkpoints were written, with the value their code had.
    LEGACY_SETTINGS: dict[str, Any] = {"bfloat16": False}  # before the setting existed

    def __init__(
        self, config: SACConfig, out: str | Path, quiet: bool = False, task: Task | None = None
    ) -> None:
        if config.total_steps < 1 or config.eval_every < 1:
            raise ValueError(f"need total_steps >= 1 and eval_every >= 1, got {config}")
        self.config = config
        self.quiet = quiet
        # SAC needs no torch cost: a plain Gymnasium id without a task is built by gym.make
        self.task = find_task(config.env) if task is None else task
        if self.task is not None and self.task.env_id != config.env:
            raise ValueError(f"config.env is {config.env!r} but the task is {self.task.env_id!r}")
        kw: dict[str, Any] = {"max_episode_steps": config.max_steps} if config.max_steps else {}
        make = self.task.make_env if self.task is not None else partial(gym.make, config.env)
        self.env = make(**kw)
        self.eval_env = make(**kw)
        space = self.env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"SAC needs a continuous (Box) action space, got {space}")
        assert self.env.observation_space.shape is not None
        self.obs_dim, self.act_dim = int(self.env.observation_space.shape[0]), int(space.shape[0])
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.learner = SACLearner(self.obs_dim, self.act_dim, config, config.seed)
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim, capacity=config.buffer_size, seed=config.seed)
        self.rng = np.random.default_rng(config.seed + 17)
        self.run = RunDir(out)
        self.ckpt_dir = self.run.checkpoint_dir
        self.steps = 0
        self.episodes = 0
        self.evals: list[tuple[int, float]] = []
        self.wall_s = 0.0
        self._obs: np.ndarray | None = None
        self._stop: int | None = None

    def scale(self, a: np.ndarray) -> np.ndarray:
        """``[-1, 1]`` to the env's bounds."""
        return (self.low + (np.asarray(a, dtype=np.float64) + 1.0) * 0.5 * (self.high - self.low)).astype(
            np.float32
        )

    @property
    def command(self) -> str:
        """The command whose runs this agent writes and resumes (``run.json``, checkpoints)."""
        return f"train {self.name.lower()}"

    def save_checkpoint(self) -> None:
        """Everything needed to continue, atomically (temp folder, then rename)."""

        def write(folder: Path) -> None:
            self.buffer.save(folder / "buffer.npz")
            state = dict(
                command=self.command,
                mbplan_version=mbplan_version(),
                config=dataclasses.asdict(self.config),
                learner=self.learner.state_dict(),
                rng=self.rng.bit_generator.state,
                steps=self.steps,
                episodes=self.episodes,
                evals=self.evals,
                wall_s=self.wall_s,
                obs=self._obs,
                env_rng=self.env.unwrapped.np_random.bit_generator.state,
                env_state=_env_state(self.env),
                **self._extra_state(folder),
            )
            save_state(state, folder / "state.pt")

        self.run.write_checkpoint(write)

    def _extra_state(self, folder: Path) -> dict[str, Any]:
        """What a subclass adds to the checkpoint (it may also write files into ``folder``)."""
        return {}

    def _read_extra(self, folder: Path, state: dict[str, Any]) -> Any:
        """Read the files :meth:`_extra_state` wrote (raising :class:`CheckpointError` when
        one is damaged), before anything is restored."""
        return None

    def _restore_extra(self, folder: Path, state: dict[str, Any], extra: Any) -> None:
        """Restore what :meth:`_extra_state` saved (``extra``: what :meth:`_read_extra` read)."""

    def load_checkpoint(self) -> bool:
        """Restore the newest usable checkpoint; False if none.

        Raises:
            RunError: the checkpoint was written with other settings or by another
                command, or none is usable (each damaged file named).
        """
        return self.run.load_checkpoint(self._load_from) is not None

    def _load_from(self, path: Path) -> bool:
        state = load_state(path / "state.pt")
        check_command(state, self.command, path)
        mine = dataclasses.asdict(self.config)
        diff = changed_settings(
            state["config"], mine, free=("total_steps", "device", "compile"), legacy=self.LEGACY_SETTINGS
        )
        if diff:
            raise RunError(f"--resume with changed settings: {diff}")
        buffer = read_file(path / "buffer.npz", ReplayBuffer.load)
        extra = self._read_extra(path, state)
        self.buffer = buffer
        self.learner.load_state_dict(state["learner"])
        self.rng.bit_generator.state = state["rng"]
        self.steps, self.episodes = state["steps"], state["episodes"]
        self.evals, self.wall_s = list(state["evals"]), state["wall_s"]
        self.run.resume_progress(len(self.evals))  # one row per evaluation
        self._restore_extra(path, state, extra)
        if state["obs"] is not None:
            self.env.reset(seed=self.config.seed)  # then put the episode back where it was
            self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
            if state["env_state"] is not None:
                _set_env_state(self.env, state["env_state"])
                self._obs = state["obs"]
            else:  # the env's state cannot be put back: never pair the saved obs with another state
                self._obs, _ = self.env.reset()
                self.episodes += 1
                print(
                    f"{self.config.env}: the env's state cannot be restored, so the episode interrupted at "
                    f"step {self.steps} ends at the checkpoint and a new one starts",
                    file=sys.stderr,
                )
        return True

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self._stop = signum

    def train(self, resume: bool = False) -> dict[str, Any]:
        """Run (or continue) to ``total_steps``; returns the summary."""
        cfg = self.config
        self.run.claim(self.command, resume)
        if resume and not self.load_checkpoint():
            self.run.start_over(self.quiet)
        self.run.write_config(dataclasses.asdict(cfg))
        handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        t0 = time.perf_counter() - self.wall_s
        bar = tqdm(total=cfg.total_steps, initial=self.steps, unit="step", disable=self.quiet, leave=False)
        try:
            if self._obs is None:
                self._obs, _ = self.env.reset(seed=cfg.seed)
            while self.steps < cfg.total_steps:
                if self._stop is not None:
                    self.wall_s = time.perf_counter() - t0
                    self.save_checkpoint()
                    raise KeyboardInterrupt(f"signal {self._stop}")
                self._step()
                bar.update(1)
                if self.steps % cfg.eval_every == 0:
                    self.wall_s = time.perf_counter() - t0
                    self._evaluate()
                    self.save_checkpoint()
        finally:
            bar.close()
            for s, h in handlers.items():
                signal.signal(s, h)
        self.wall_s = time.perf_counter() - t0
        return self._finish()

    def _step(self) -> None:
        cfg = self.config
        assert self._obs is not None
        if self.steps < cfg.learning_starts:
            a = self.rng.uniform(-1.0, 1.0, self.act_dim)
        else:
            a = self.learner.act(self._obs)
        nxt, reward, terminated, truncated, _ = self.env.step(self.scale(a))
        self.buffer.add(self._obs, a, nxt, float(reward), bool(terminated), bool(truncated))
        self.steps += 1
        if terminated or truncated:
            self.episodes += 1
            self._obs, _ = self.env.reset()
        else:
            self._obs = nxt
        if self.steps >= cfg.learning_starts:
            self._learn()

    def _learn(self) -> None:
        """The updates after one env step: ``gradient_steps`` on replay batches."""
        for _ in range(self.config.gradient_steps):
            self.learner.update(self.buffer.sample(self.config.batch_size))

    def _evaluate(self) -> None:
        cfg = self.config
        ret = evaluate(
            self.eval_env,
            lambda o: self.learner.act(o, deterministic=True),
            cfg.eval_episodes,
            10_000 + cfg.seed * 100,
            self.scale,
        )
        self.evals.append((self.steps, ret))
        elapsed = self.wall_s
        row = dict(
            env_steps=self.steps,
            eval_return=ret,
            episodes=self.episodes,
            alpha=self.learner.alpha,
            wall_s=elapsed,
            **self._progress_extra(),
        )
        self.run.append_progress(row, step=self.steps)
        if not self.quiet:
            tqdm.write(
                f"step {self.steps}: eval return {ret:.1f}, alpha {self.learner.alpha:.3f}, {elapsed:.0f} s"
            )

    def _progress_extra(self) -> dict[str, Any]:
        """Columns a subclass adds to each ``progress.csv`` row."""
        return {}

    def _finish(self) -> dict[str, Any]:
        from mbplan.plotting import plot_eval_curve

        steps = [s for s, _ in self.evals]
        rets = [r for _, r in self.evals]
        if self.evals:
            plot_eval_curve(
                {self.name: (steps, rets)},
                self.run.path / "learning_curve.png",
                title=f"{self.name} on {self.config.env}",
            )
        summary = dict(
            final_return=rets[-1] if rets else math.nan,
            best_return=max(rets) if rets else math.nan,
            eval_steps=steps,
            eval_returns=rets,
            env_steps=self.steps,
            episodes=self.episodes,
            wall_s=self.wall_s,
            s_per_env_step=self.wall_s / max(1, self.steps),
            **self._progress_extra(),
        )
        self.run.write_summary(summary)
        return summary


def _env_state(env: gym.Env) -> Any:
    """The physical state of a Gymnasium env mid-episode, where it can be read."""
    raw: Any = env.unwrapped
    if hasattr(raw, "data") and hasattr(raw, "model"):  # MuJoCo
        return ("mujoco", raw.data.qpos.copy(), raw.data.qvel.copy(), _elapsed(env))
    if hasattr(raw, "state"):
        return ("state", np.array(raw.state, dtype=np.float64), _elapsed(env))
    return None


def _elapsed(env: gym.Env) -> int | None:
    """Steps the ``TimeLimit`` wrapper has counted this episode (None without one)."""
    try:
        return int(env.get_wrapper_attr("_elapsed_steps") or 0)
    except AttributeError:
        return None


def _set_env_state(env: gym.Env, state: Any) -> None:
    if state is None:
        return
    raw: Any = env.unwrapped
    elapsed = state[-1]
    if state[0] == "mujoco":
        raw.set_state(state[1], state[2])
    elif callable(getattr(raw, "set_state", None)):  # mbplan's own envs
        raw.set_state(state[1])
    else:  # Gymnasium's classic-control envs keep a plain attribute
        raw.state = state[1].copy()
    if elapsed is not None:
        env.set_wrapper_attr("_elapsed_steps", elapsed)
