"""SAC's networks: the tanh-squashed Gaussian policy and the twin Q networks.

Their forward passes keep each layer's input (``forward_layers``), which the
hand-written gradients (:mod:`mbplan.agents.sac.gradients`) take. Initial weights come
from an explicit generator, drawn as ``nn.Linear`` draws them.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

#: The precision of the update's hidden-to-hidden products under ``SACConfig.bfloat16``.
LOW = torch.bfloat16


def low_product(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` (2-D or batched) from bfloat16 copies, accumulated in float32 by the
    kernel and returned as float32 (rounded to bfloat16's 8 bits on the way)."""
    product = torch.bmm if a.ndim == 3 else torch.mm
    return product(a.to(LOW), b.to(LOW)).float()


def linear(d_in: int, d_out: int, generator: torch.Generator | None = None) -> nn.Linear:
    """``nn.Linear(d_in, d_out)`` initialised as ``nn.Linear`` does (Kaiming-uniform
    weights, biases uniform in ``+-1 / sqrt(d_in)``) from ``generator``, without drawing
    from the global RNG (None: the global RNG, as ``nn.Linear`` itself)."""
    layer = torch.nn.utils.skip_init(nn.Linear, d_in, d_out)
    with torch.no_grad():
        nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
        bound = 1 / math.sqrt(d_in) if d_in > 0 else 0.0
        nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return layer


def mlp(sizes: list[int], generator: torch.Generator | None = None) -> nn.Sequential:
    """ReLU MLP with the given layer sizes (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(linear(sizes[i], sizes[i + 1], generator))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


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


def _squashed_action(mu: Tensor, raw_log_std: Tensor, eps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``log sigma`` (clamped), ``sigma`` and ``a = tanh(mu + sigma eps)``."""
    log_std = raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    std = log_std.exp()
    return log_std, std, torch.tanh(torch.addcmul(mu, std, eps))


def squash(mu: Tensor, raw_log_std: Tensor, eps: Tensor) -> Squashed:
    """``a = tanh(mu + sigma eps)`` and ``log pi(a)`` by the change of variables.

    ``log pi(a) = sum_j [log N(eps_j) - log sigma_j - log(1 - a_j^2 + 1e-6)]``; the
    1e-6 keeps the log finite as ``|a| -> 1``.
    """
    log_std, std, action = _squashed_action(mu, raw_log_std, eps)
    gauss = -0.5 * eps * eps - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = (gauss - torch.log(1 - action * action + 1e-6)).sum(-1)
    return Squashed(raw_log_std, std, eps, action, log_prob)


class SquashedGaussianActor(nn.Module):
    """``a = tanh(mu(s) + sigma(s) eps)``, with its log-density.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        hidden: hidden layer sizes (at least one).
        generator: draws the initial weights (as ``nn.Linear`` draws them, layer by
            layer, input first, then the mean and log-std heads); the global RNG is
            not touched.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: list[int], generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("the actor needs at least one hidden layer")
        self.body = mlp([obs_dim, *hidden], generator)
        self.body.append(nn.ReLU())
        self.mu = linear(hidden[-1], act_dim, generator)
        self.log_std = linear(hidden[-1], act_dim, generator)
        self._body_layers = [m for m in self.body if isinstance(m, nn.Linear)]

    def body_layers(self) -> list[nn.Linear]:
        """The body's linear layers, input first (each is followed by a ReLU); listed once,
        as the layers stay the same modules (``to`` moves their parameters in place)."""
        return self._body_layers

    def forward(
        self, obs: Tensor, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Actions ``(B, nu)`` in ``[-1, 1]`` and their log-probabilities ``(B,)``."""
        _, sq = self.forward_layers(obs, self._noise(obs, deterministic, generator))
        return sq.action, sq.log_prob

    def act(
        self, obs: Tensor, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> Tensor:
        """The actions :meth:`forward` returns, ``(B, nu)``, the same numbers and draws,
        without their log-probabilities: an action of one observation is ~35 small
        operations, a third of them the log-density's."""
        eps = self._noise(obs, deterministic, generator)
        mu, raw_log_std = self._heads(self._body(obs)[-1], eps.shape[1])
        return _squashed_action(mu, raw_log_std, eps)[2]

    def _noise(self, obs: Tensor, deterministic: bool, generator: torch.Generator | None) -> Tensor:
        """The policy's ``eps`` ``(B, nu)`` for ``obs``: zeros, or a draw from ``generator``."""
        shape = (obs.shape[0], self.mu.out_features)
        if deterministic:
            return obs.new_zeros(shape)
        return torch.randn(shape, generator=generator, device=obs.device, dtype=obs.dtype)

    def head(self) -> tuple[Tensor, Tensor]:
        """The mean and log-std heads as one ``(2 nu, h)`` layer and its bias."""
        return torch.cat([self.mu.weight, self.log_std.weight]), torch.cat([self.mu.bias, self.log_std.bias])

    def forward_layers(self, x: Tensor, eps: Tensor, low: bool = False) -> tuple[list[Tensor], Squashed]:
        """The squashed sample for inputs ``x`` ``(R, nx)`` and noise ``eps`` ``(R, nu)``,
        and each layer's input (``x``, then the ReLU outputs), which :meth:`grads`
        takes; ``low``: the hidden-to-hidden products in bfloat16."""
        hs = self._body(x, low)
        return hs, squash(*self._heads(hs[-1], eps.shape[1]), eps)

    def _body(self, x: Tensor, low: bool = False) -> list[Tensor]:
        """``x`` and each body layer's ReLU output (``low``: as :meth:`forward_layers`)."""
        hs = [x]
        h = x
        for i, lin in enumerate(self.body_layers()):
            if low and i > 0:
                h = low_product(h, lin.weight.t()).add_(lin.bias).relu_()
            else:
                h = torch.addmm(lin.bias, h, lin.weight.t()).relu_()
            hs.append(h)
        return hs

    def _heads(self, h: Tensor, nu: int) -> tuple[Tensor, Tensor]:
        """The mean and the raw log-std ``(R, nu)`` from the last ReLU output ``h``."""
        w, b = self.head()
        out = torch.addmm(b, h, w.t())
        return out[:, :nu], out[:, nu:]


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
        generator: draws the initial weights (the global RNG is not touched).
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: list[int], generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        gen = torch.default_generator if generator is None else generator
        for d_in, d_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(d_in)
            self.weights.append(
                nn.Parameter(torch.empty(2, d_in, d_out).uniform_(-bound, bound, generator=gen))
            )
            self.biases.append(nn.Parameter(torch.empty(2, 1, d_out).uniform_(-bound, bound, generator=gen)))
        self._pairs = list(zip(self.weights, self.biases, strict=True))

    def layers(self) -> list[tuple[Tensor, Tensor]]:
        """Each layer's ``(weight, bias)``, input first: the parameters themselves, listed
        once (a ``ParameterList``'s indexing costs microseconds, six times per pass)."""
        return self._pairs

    def _apply(self, fn: Any, recurse: bool = True) -> Any:
        """As ``nn.Module._apply`` (``to``, ``cuda``, ...), listing :meth:`layers` again."""
        out = super()._apply(fn, recurse)
        self._pairs = list(zip(self.weights, self.biases, strict=True))
        return out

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
        layers = self.layers()
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            product = low_product(h, w) if low and 0 < i < last else torch.bmm(h, w)
            h = product.add_(b)  # cheaper than baddbmm's broadcast copy of b
            if i < last:
                h = h.relu_()
                inputs.append(h)
        return h.squeeze(-1), inputs
